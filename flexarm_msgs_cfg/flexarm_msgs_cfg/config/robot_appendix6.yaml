# The planar two-link flexible arm of De Luca & Siciliano (1993b) with gravity, two assumed modes
# per link, exactly as printed in appendix 6 of Arteaga Pérez (1996). Every value carries its unit.
# Loaded and validated by flexarm_msgs_cfg.robot.load_robot (a missing key, a wrong type, NaN or a
# non-positive mass, length, inertia or frequency is refused with the key and the value named).
robot:
  name: deluca_siciliano_2link
  gravity: {value: 9.81, unit: m/s^2}
  links:
    link1:
      rho:  {value: 1.0,    unit: kg/m}    # linear density
      l:    {value: 0.5,    unit: m}       # length
      d:    {value: 0.25,   unit: m}       # distance of the centre of mass from the joint
      M:    {value: 0.5,    unit: kg}      # link mass
      Mh:   {value: 1.0,    unit: kg}      # hub mass
      Jo:   {value: 0.0083, unit: kg*m^2}  # link inertia about the joint (as printed)
      Jh:   {value: 0.1,    unit: kg*m^2}  # hub inertia
      EI:   {value: 10.0,   unit: N*m^2}   # flexural rigidity (not used by the model equations)
      phi_e:   {value: [0.39, 0.36],  unit: "1"}    # phi_1j(l_1), j = 1, 2
      dphi_e:  {value: [1.34, -1.38], unit: 1/m}    # phi'_1j(l_1)
      v:       {value: [0.069, 0.12], unit: kg}     # v_1j = int rho phi_1j dx
      w:       {value: [0.026, 0.0405], unit: kg*m} # w_1j = int rho phi_1j x dx
      f_mode:  {value: [1.40, 5.10],  unit: Hz}     # omega_1j = 2 pi f
    link2:
      rho:  {value: 1.0,    unit: kg/m}
      l:    {value: 0.5,    unit: m}
      d:    {value: 0.25,   unit: m}
      M:    {value: 0.5,    unit: kg}
      Mh:   {value: 1.0,    unit: kg}
      Jo:   {value: 0.0083, unit: kg*m^2}
      Jh:   {value: 0.1,    unit: kg*m^2}
      EI:   {value: 10.0,   unit: N*m^2}
      phi_e:   {value: [1.49, -0.75],  unit: "1"}
      dphi_e:  {value: [4.30, -15.49], unit: 1/m}
      v:       {value: [0.28, 0.30],   unit: kg}
      w:       {value: [0.104, 0.073], unit: kg*m}
      f_mode:  {value: [5.21, 32.46],  unit: Hz}
  payload:
    Mp: {value: 0.1,    unit: kg}
    Jp: {value: 0.0005, unit: kg*m^2}
  # Structural damping d_jj = zeta_sqrt_k * sqrt(k_jj) on the elastic coordinates (appendix 6:
  # 0.1); the joints have no friction (d11 = d22 = 0).
  damping:
    structural_factor: {value: 0.1, unit: sqrt(kg/s^2)*s}
    joint: {value: [0.0, 0.0], unit: N*m*s/rad}
  # Eigenschaft 2.1: bound on the elastic coordinates used by the safety layer (not by the model).
  delta_bound: {value: 0.2, unit: m}
