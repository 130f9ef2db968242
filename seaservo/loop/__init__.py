"""The one-process closed loop: the wing where the services' pure cores meet.

Owns what runs a mission in one process for experiments, tests and benchmarks: the step
loop (:mod:`seaservo.loop.mission`: the plant, a measurement, the planner with its
decisions, the actuator's plan buffer), the rendered-then-estimated measurement
(:mod:`seaservo.loop.vision`: simplant's camera into vision's estimator), the rendered
frame source (:mod:`seaservo.loop.frames`) and the loop's telemetry
(:mod:`seaservo.loop.telemetry`: the messages of each step into the recorder's entities).

This is the only place besides the CLI and the benchmarks that combines several
services' modules; no service imports another, and nothing here imports the CLI
(``seaservo.cli``, ``seaservo.commands``). The messages the loop records are built by the
services' own functions (the Plan by the planner's decisions, the Command by the
actuator's buffer, the Estimate by vision's estimator).
"""
