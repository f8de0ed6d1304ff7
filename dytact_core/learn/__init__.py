"""Contacts for learning pipelines: Parquet tables, a join to LeRobot episodes, a PyTorch Dataset.

- :mod:`.parquet`: the contacts schema (:mod:`dytact_core.export`) as a
  Parquet table with one row per frame, which Hugging Face ``datasets``,
  pyarrow and pandas load as it is (``dytact export --format parquet``);
- :mod:`.lerobot`: a LeRobot episode joined to that table by timestamp;
- :mod:`.dataset`: a ``torch.utils.data.Dataset`` over any export (npz, h5,
  parquet), with its collate.

pyarrow and pandas come with the ``parquet`` extra; each module imports them
only when called, so ``import dytact_core`` never needs them.
"""
