"""The `rtlog` command: inspect, plot, export, check and recover rtcore MCAP logs."""
