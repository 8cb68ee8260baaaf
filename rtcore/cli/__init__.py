"""The command line: the `rtcore` and `sim-plant` commands, the wiring that assembles the
controller around a HAL backend, and the reports. The only part of rtcore (with
rtcore.tools) that may import every other package."""
