"""The plant: the arm and its wire. :mod:`.model` (pure functions over :class:`~.model.Params`,
the physics written once for the emulator's truth and the filters' prediction),
:mod:`.hysteresis` (the martensite fraction's return-point memory) and :mod:`.disturbances`
(the heat and torque noise a disturbed truth is driven with)."""
