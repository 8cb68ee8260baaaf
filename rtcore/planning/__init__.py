"""Paths, trajectories and their planning: time-optimal timing under torque limits (toppra),
Cahill's tolerance scheme (Sec. III, Steps 1-4), the q_d'' Kalman low-pass, replanning off the
control thread. Pure computation: models and trial runs are passed in."""
