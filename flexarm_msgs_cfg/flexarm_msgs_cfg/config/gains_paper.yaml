# Controller parameters of the report (Arteaga Pérez 1996, section 3): gains (3.49)/(3.50),
# eps and beta of (3.56), D_Delta of (3.57). Read by flexarm_msgs_cfg.scenario.load_controller.
controller:
  law: "3.1"                 # "3.1" (Gl. 3.23/3.24) or "3.2" (Gl. 3.23/3.57)
  discretization: direct     # direct (needs >= ~7.3 kHz) or sampled (stable at 1 kHz)
  rate: {value: 10000, unit: Hz}
  K_p: [18.0, 18.0, 0.5, 0.5, 0.5, 0.5]       # (3.49), N*m*s/rad resp. N*s/m
  Lambda: [1.0, 1.0, 0.1, 0.1, 0.1, 0.1]      # (3.50), 1/s
  eps: 1.0e-5                                 # eps_ij of (3.56), m^2/s^2 (one value for all)
  beta: 1.0e-3                                # beta_ij of (3.56), 1/s
  D_Delta_factor: 0.1                         # D_Delta = 0.1 sqrt(k), the old D_delta (3.57)
  # model_damping_factor: 0.1                 # structural damping of the controller's model
