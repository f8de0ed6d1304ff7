"""colcon wrapper of the DyTact nodes; the code is in the `dytact_nodes` package."""
