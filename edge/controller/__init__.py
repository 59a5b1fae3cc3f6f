"""The station controller: wires vision, fieldbus, motion and safety into one asyncio program.

* `sequencer`: one bag's cycle as a pure transition table (events in, commands out).
* `journal`: the SQLite result journal (nothing lost, nothing duplicated).
* `station`: the asyncio shell (`Station`) that feeds the sequencer and PackML and runs their commands;
  `acting` (PackML commands and the acting states' work), `cycle` (the sequencer's commands carried
  out), `views` (grabs, poses, kept captures), `publisher`
  (results and status on the buses) and `maintenance` (the technician's API, served by `control`).
* `assembly`: `assemble(cfg, plant)`, the one assembly of every station (an `AsyncExitStack`),
  and `StopSignals`; `hardware` runs it around the real plant (`edge run --config`),
  `sim_station` around the simulated one (`edge run --sim`: the rooms' `sim` drivers, and the
  PLC, conveyor and operator of `sim_plant`).
* `cli`: `edge run`, `edge history`, `edge bench modbus|soak`.

Importing this package imports nothing heavy; the config sections live in `config`.
"""
