"""The station controller: wires vision, fieldbus, motion and safety into one asyncio program.

* `sequencer`: one bag's cycle as a pure transition table (events in, commands out).
* `journal`: the SQLite result journal (nothing lost, nothing duplicated).
* `station`: the asyncio shell (`Station`) that feeds the sequencer and PackML and runs their commands;
  `acting` (PackML commands and the acting states' work), `cycle` (the sequencer's commands carried
  out), `views` (grabs, poses, kept captures), `publisher`
  (results and status on the buses) and `maintenance` (the technician's API, served by `control`).
* `sim_station`: the simulated plant (PLC, conveyor, operator, rig, camera) for `edge run --sim`.
* `cli`: `edge run`, `edge history`, `edge bench modbus|soak`.

Importing this package imports nothing heavy; the config sections live in `config`.
"""
