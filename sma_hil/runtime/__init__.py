"""The runtime: a run assembled and driven. :mod:`.cycle` (one control cycle, no I/O),
:mod:`.host_link` (the host's protocol session with the rig), :mod:`.loop` (receive, deadlines,
the log clock), :mod:`.session` (:class:`~.session.Run`, the one assembly of a run) and
:mod:`.offline` (a run with no bus)."""
