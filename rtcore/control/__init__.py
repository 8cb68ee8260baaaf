"""The controller's cycle and its maths: the loop's tasks (read, estimate, detect, supervise,
control, write, record), the computed-torque controller (Eqs. 5, 13, 14, 27), the encoder
state filter, the NN fault estimator (Eqs. 20-25) and the fuzzy supervisor (Sec. V)."""
