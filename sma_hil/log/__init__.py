"""The run's log: its contract (:mod:`.schema`), the recorder that writes it off the cycle
(:mod:`.recorder`, composing the cycle's queue :mod:`.handoff`, its pipe :mod:`.pipe` and the
supervision :mod:`.process` of its writer process :mod:`.writer`, which keeps the review's
numbers :mod:`.summary` and serves the live view :mod:`.live`), and the tools that read it
(:mod:`.reader`), review it (:mod:`.review`), plot it (:mod:`.plot`), replay it through an
estimator (:mod:`.replay`) and export it (:mod:`.export`).

Nothing here imports the loop or the rig. What a user reads is printed by the command line
(:mod:`sma_hil.cli`); only the writer process writes to its own stderr, which the recorder
keeps for its error.
"""
