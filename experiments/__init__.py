"""The experiment drivers: what a person runs end to end over the services. `train` (learn an
agentic policy and evaluate it against the baselines, with its oracle warm start), `headroom`
(what a supervisor can add on top of each frozen policy) and the paired evaluation both report
with (docs/training.md, docs/oracle.md). They sit above the trainer service, which they start as
a process and talk to as a client, and above the simulation workers they run."""
