"""The rig side of the bus: the wire protocol read from the DBC (:mod:`.protocol`), the buses
(:mod:`.buses`, :mod:`.slcan`), and the plant emulator that stands in for a rig: the rig's
firmware as a state machine told the time (:mod:`.firmware`), the schedules that drive it in
lockstep or in real time (:mod:`.schedules`), their composition on a bus (:mod:`.emulator`),
the injectable faults (:mod:`.faults`) and ``sma-hil emulate`` (:mod:`.emulate`).

Nothing here imports the loop, the estimators or the log.
"""
