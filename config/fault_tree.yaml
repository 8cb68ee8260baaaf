# The paper's fuzzy fault tree (Section V, Eq. 28): the accommodation signal A is raised by
# an error in the robot dynamics (X3), or by a path-tracking error together with actuator
# saturation (X1 and X2).
#
# The paper gives neither these fuzzy sets nor the numbers behind its example
# (V = 0.066, 0.066, 0.059). The trapezoids below are OUR choice, plausible for a drive
# near its limits on a time-optimal path: tracking errors are common (X1 ~ 20-25 %),
# saturation less so with a long right tail (X2 ~ 6-7 %), a genuine dynamics change is rare
# (X3 ~ 1.5 %). They were picked so that `rtcore fault-tree config/fault_tree.yaml` gives
# V(P_A1, P_A) = V(P_A2, P_A) = 0.0659 and V(P_A3, P_A) = 0.0589, which round to the
# paper's 0.066 / 0.066 / 0.059. X1 and X2 tie in this tree whatever their sets are
# (setting either to 0 removes the whole AND branch); X3 comes lower because its sum of
# corners (0.060) is below that of the product X1*X2 (0.067).
#
# probability: [qL, pL, pR, qR], 0 <= qL <= pL <= pR <= qR <= 1 (Eq. 31).
fault_tree:
  label: accommodation signal
  top: "X3 | (X1 & X2)"
  events:
    X1: {label: path-tracking error, probability: [0.15, 0.20, 0.25, 0.30]}
    X2: {label: actuator saturation, probability: [0.05, 0.06, 0.07, 0.10]}
    X3: {label: robot dynamics error or other fault, probability: [0.012, 0.014, 0.016, 0.018]}
