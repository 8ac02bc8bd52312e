"""``sma-hil identify``: fit the plant's parameters to a rig's logs (docs/IDENTIFY.md).

:mod:`~sma_hil.identify.records` reads the logs and checks their excitation,
:mod:`~sma_hil.identify.problem` is the least-squares problem (the plant model,
:func:`sma_hil.plant.model.step`, the emulator's own physics, run from its initial state under a
log's voltages), :mod:`~sma_hil.identify.fit` the multistart fit,
:mod:`~sma_hil.identify.uncertainty` the intervals and verdicts, and
:mod:`~sma_hil.identify.report` the table, the configuration file and the plot.
"""
