"""GPIO: the pins on the Pi's header, behind gpiozero pin factories chosen by name.

* `edge.gpio.base`: pin names (`PinName`, `bcm_pin`), the pin-factory interface (`PinFactory`), what
  each ``[gpio]`` input means (`INPUT_MEANING`), and the one-owner-per-pin rule (`check_one_owner`).
* `edge.gpio.config`: the ``[gpio]`` section (its inputs and the ``pin_factory`` name).
* `edge.gpio.factory`: `make_pin_factory` and the registry of factories (``mock``, ``lgpio``,
  ``rpigpio``), each imported only when chosen, so a laptop needs no lgpio.
* `edge.gpio.sim`: the simulated back-end (gpiozero's ``MockFactory``) and helpers that drive its
  pins like wires.

The users (the fieldbus `GpioInputs`, the safety `GpioPermissive`, the gpio-stepper motion driver)
take one injected factory; none of them opens one itself.  See docs/station.md.
"""
