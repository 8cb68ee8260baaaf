# A second fault tree, not from the paper, to show that the arithmetic handles any
# AND / OR / NOT expression: "joint 2 leaves its tolerance band undetected".
# Fuzzy sets are illustrative, not measured.
#
# Two events are barriers (HB, ACC): they appear negated, so eliminating them
# (probability 0) makes the top event worse and their importance V comes out negative.
fault_tree:
  label: joint-2 excursion beyond tolerance
  top: "ENC | (CAN & ~HB) | (DER & (TEMP | SUPPLY)) | (MASS & ~ACC)"
  events:
    ENC:    {label: encoder count loss,                  probability: [0.001, 0.002, 0.003, 0.005]}
    CAN:    {label: burst of lost CAN frames,            probability: [0.01, 0.02, 0.03, 0.05]}
    HB:     {label: heartbeat monitor catches the loss,  probability: [0.90, 0.95, 0.97, 0.99]}
    DER:    {label: drive derates its torque,            probability: [0.10, 0.20, 0.30, 0.40]}
    TEMP:   {label: drive over-temperature,              probability: [0.02, 0.03, 0.04, 0.06]}
    SUPPLY: {label: supply voltage sag,                  probability: [0.01, 0.015, 0.02, 0.03]}
    MASS:   {label: payload or link-mass change,         probability: [0.05, 0.08, 0.10, 0.15]}
    ACC:    {label: reconfiguration accommodates in time, probability: [0.80, 0.90, 0.95, 0.98]}
