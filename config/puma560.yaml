# PUMA 560, joints 2 and 3: the Armstrong / Corke parameter set
# (Corke & Armstrong-Helouvry, ICRA 1994), as in Peter Corke's Robotics Toolbox
# models.DH.Puma560. Standard DH; joint 1 held at q1 = 0; wrist links left out.
# Units: m, kg, kg*m^2, N*m, N*m*s/rad (motor side, scaled by G^2 to the joint).
gravity_m_s2: 9.81
base_link:            # link 1 of the DH chain, fixed at q1 = 0: only its frame matters
  alpha_rad: 1.5707963267948966
  a_m: 0.0
  d_m: 0.0
links:
  - name: link2       # DH link 2: the upper arm
    a_m: 0.4318
    d_m: 0.0
    alpha_rad: 0.0
    mass_kg: 17.4
    com_m: [-0.3638, 0.006, 0.2275]          # centre of mass in the link frame
    inertia_kgm2: [0.13, 0.524, 0.539, 0.0, 0.0, 0.0]   # Ixx Iyy Izz Ixy Iyz Ixz about the COM
    motor_inertia_kgm2: 200.0e-6              # Jm
    gear_ratio: 107.815                       # G
    viscous_nms_rad: 0.817e-3                 # B, motor side
    coulomb_nm: [0.126, -0.071]               # Tc for qd > 0, qd < 0, motor side
  - name: link3       # DH link 3: the forearm
    a_m: 0.0203
    d_m: 0.15005
    alpha_rad: -1.5707963267948966
    mass_kg: 4.8
    com_m: [-0.0203, -0.0141, 0.070]
    inertia_kgm2: [0.066, 0.086, 0.0125, 0.0, 0.0, 0.0]
    motor_inertia_kgm2: 200.0e-6
    gear_ratio: -53.7063
    viscous_nms_rad: 1.38e-3
    coulomb_nm: [0.132, -0.105]
payload:              # optional point mass at the wrist, in the link-3 frame
  mass_kg: 0.0
  position_m: [0.0, 0.0, 0.4318]
