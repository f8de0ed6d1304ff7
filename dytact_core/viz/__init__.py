"""Pictures of a capture and a fit, in one place.

- :mod:`.heatmap`: the contact colour map (:func:`~.heatmap.heat`) and the
  heatmap panels of the accumulated map on the canonical hand, as the demo
  and the benchmark write them, and the benchmark's held-out view panels;
- :mod:`.sheet`: contact sheets, every view of one frame tiled (``dytact synth``);
- :mod:`.recording`: a Rerun recording (.rrd) of a fit or a processed bag
  (``dytact view``); needs the ``viz`` extra (rerun-sdk), imported only there.

Importing this package imports neither rerun nor any other optional extra.
"""
