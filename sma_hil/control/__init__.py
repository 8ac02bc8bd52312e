"""Control: what voltage to command, and the safety that has the last word on it.

:mod:`.base` (the :class:`Controller` interface and :class:`OpenLoop`, a voltage profile),
:mod:`.pid` (:class:`Pid` on the angle), :mod:`.factory` (:func:`make_controller` from a
configuration), :mod:`.profiles` (voltage profiles and angle references) and :mod:`.safety`
(the clamp, the trips and the heat bound). The names below are the package's public surface.
"""

from .base import Controller, OpenLoop
from .factory import make_controller
from .pid import Pid

__all__ = ["Controller", "OpenLoop", "Pid", "make_controller"]
