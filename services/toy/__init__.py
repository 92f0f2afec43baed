"""Toy services that exercise the bus, the runners and the recorder until the real ones land:
a point-mass plant (the clock master), a PD controller that drives it to a target, and load
services that publish payloads of a chosen size (for `vmnav bench bus`)."""
