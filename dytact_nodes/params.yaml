# DyTact node parameters at their defaults (ROS 2 parameters file). Copy it, change
# what you need, and pass it to a node with `--ros-args --params-file FILE`; the
# launch file loads this one before the launch arguments' values.
# Made by dytact_nodes.nodes.wiring.parameters_yaml(); a test keeps it in step with the nodes.

dytact_recorder:
  ros__parameters:
    # bag to write (.mcap file, or a folder name for a rosbag2 directory)
    out: ''
    # topics to record (empty: the DyTact outputs)
    # topics: [a, b]  (string[], empty by default)
    # TOPIC=pkg/msg/Type for topics outside the contract
    # types: [a, b]  (string[], empty by default)
    # seconds between flushes to the file (> 0)
    flush_period: 0.5
    # log time: header stamp or receive time
    stamp: header
    # finish after /dytact/contact/end_of_stream
    stop_on_end: false
    # write /tf_static (camera frames from the extrinsics, world -> hand_canonical) when closing
    tf_static: true
    # also record the fitting node's dytact/fit/progress statuses on /diagnostics
    record_progress: false
    # seconds without a message before finishing at the end of stream
    settle: 0.5
    # seconds after the end of stream and the last message to give up waiting for the last frame
    end_grace: 5.0

dytact_contact:
  ros__parameters:
    # exit after the first sequence (what `dytact replay` runs); false: one sequence after another, each ended by the fitting node's end of stream, its accumulated map started afresh
    one_shot: false
    # contact threshold in metres (> 0)
    tau: 0.004
    # hand template the surfels are bound to
    hand_model: procedural
    # folder with MANO_*.pkl for hand_model mano
    mano_dir: ''
    # distance to the object surfels' disks or to their centres
    readout: disks
    # disk radius in standard deviations of the surfel (>= 0)
    readout_extent: 1.0
    # object surfels fainter than this are left out (>= 0)
    readout_min_opacity: 0.1
    # hand side of the readout: the fitted hand mesh or the hand surfels
    hand_readout: mesh
    # a vertex's contact: the value at the vertex (corners, with hand_readout mesh), or the mean over its faces
    vertex_values: corners
    # metres taken off every readout distance (>= 0, below tau)
    readout_offset: 0.001
    # seconds to wait for the last frame after the fitting node's end of stream and the last surfels
    end_grace: 2.0
    # seconds to wait, before the first output, for the readers that said they are ready
    output_wait: 10.0

dytact_fit:
  ros__parameters:
    # exit after the first sequence (what `dytact replay` runs); false: fit one sequence after another, each ended by the end of stream or idle_timeout
    one_shot: false
    # fitting preset: paper | cpu | tiny
    preset: cpu
    # steps per window (0: the preset's)
    iterations: 0
    # frames per window
    window: 8
    # frames between window starts (0: equal to window)
    stride: 0
    # torch device
    device: cpu
    # folder with MANO_*.pkl ('' : the built-in procedural hand)
    mano_dir: ''
    # random seed
    seed: 0
    # torch threads (0: the preset's; cpu and tiny use 1)
    threads: 0
    # JSON object of further FitConfig fields, e.g. {"density.enabled": false}
    overrides: '{}'
    # camera names in order (empty: discover /capture/<cam>/image_raw)
    # cameras: [a, b]  (string[], empty by default)
    # hand sides (empty: discover /hand/<side>/mano)
    # hands: [a, b]  (string[], empty by default)
    # use /capture/<cam>/mask: auto | on | off
    masks: auto
    # use the latched background plates /capture/<cam>/background: auto | on | off
    backgrounds: auto
    # input subscriptions: auto (best effort where a publisher offers only that, e.g. a camera driver's sensor-data profile; reliable elsewhere) | reliable | best_effort
    reliability: auto
    # match stamps within this many ms (0: exact)
    epsilon_ms: 0.0
    # seconds to wait for the last frame after the end-of-stream signal and the last input
    end_grace: 2.0
    # finish after this many seconds without input (0: never)
    idle_timeout: 0.0
    # seconds between 'waiting for' log lines
    wait_log_period: 2.0
    # seconds the discovered inputs must stay the same before subscribing
    discovery_settle: 1.0
    # complete frames held while a per-sequence input (calibration, extrinsics, object cloud) is missing
    buffer_frames: 64
    # frames a frame may complete late (published out of stamp order) and still be fitted in its place; frames reach the fitter this many frames late
    reorder_frames: 4
    # seconds to wait, before the first output, for the readers that said they are ready
    output_wait: 10.0
    # seconds between progress lines (step, loss, PSNR, ETA) in the log and on /diagnostics while a window fits (0: none)
    progress_period: 5.0

dytact_player:
  ros__parameters:
    # bag to play (.mcap file or rosbag2 folder)
    bag: ''
    # playback speed factor (> 0)
    rate: 1.0
    # start again at the end
    loop: false
    # seconds of the bag to skip
    start_offset: 0.0
    # topics to play (empty: all)
    # topics: [a, b]  (string[], empty by default)
    # topics to publish best effort, as a camera driver with the sensor-data profile does
    # best_effort: [a, b]  (string[], empty by default)
    # publish /clock
    clock: false
    # wait until every per-frame topic has this many subscribers
    wait_for_subscribers: 0
    # TOPIC=N: wait for N subscribers on TOPIC (overrides wait_for_subscribers)
    # subscribers: [a, b]  (string[], empty by default)
    # publish /dytact/end_of_stream after the last message
    end_of_stream: true
    # node names that must say they are ready on /dytact/ready before playing
    # wait_for_nodes: [a, b]  (string[], empty by default)
    # seconds to wait for wait_for_nodes (0: no limit)
    ready_timeout: 120.0
    # seconds to wait for subscribers to acknowledge everything at the end
    ack_timeout: 60.0
