"""Studies: many independent runs from a study file, on dask.distributed (``sma-hil study``).

:mod:`~sma_hil.studies.spec` reads study files into cells, :mod:`~sma_hil.studies.runner` runs
them, :mod:`~sma_hil.studies.table` keeps the resumable table, :mod:`~sma_hil.studies.report`
writes the summary, and :mod:`~sma_hil.studies.cluster` holds the Dask client (identify's too).
"""
