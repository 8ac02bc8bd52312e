"""The run's log: its contract (:mod:`.schema`), the recorder that writes it off the cycle
(:mod:`.recorder`, its pipe :mod:`.pipe` and its writer process :mod:`.writer`), and the tools
that read it (:mod:`.reader`), review it (:mod:`.review`), plot it (:mod:`.plot`) and replay it
through an estimator (:mod:`.replay`).

Nothing here imports the loop or the rig.
"""
