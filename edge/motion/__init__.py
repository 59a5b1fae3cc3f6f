"""Camera rig motion: the axis interface, its drivers, and the rules every motion follows.

* `edge.motion.base`: `Axis` / `RailAxis` / `LiftAxis` (what the controller calls), `AxisDriver`
  (what a back-end implements), `Rig`; the gate the interlocks implement is `edge.typing.MotionGate`.
* `edge.motion.drivers.open_rig`: builds the rig from ``[motion]``; drivers are imported lazily.
* Drivers, registered by name in `edge.motion.config.AXIS_DRIVERS` (`edge.motion.registry`): `sim`
  (`edge.motion.sim`), `gpio-stepper` (`edge.motion.gpio_stepper`), `plc-axis` (`edge.motion.plc_axis`).
* `edge.motion.profile`: trapezoidal profile arithmetic; `edge.motion.config`: the ``[motion]`` section.

See docs/motion.md.
"""
