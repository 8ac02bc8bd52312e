"""The rig side of the bus: the wire protocol read from the DBC (:mod:`.protocol`), the buses
(:mod:`.buses`, :mod:`.slcan`), and the plant emulator that stands in for a rig (:mod:`.emulator`,
its injectable faults in :mod:`.faults`, ``sma-hil emulate`` in :mod:`.emulate`).

Nothing here imports the loop, the estimators or the log.
"""
