scenario:
  name: paper-3.2-constant
  description: "Law 3.2, step to theta_d = [-45, 0] deg (3.51), arm without structural damping, D_Delta = 0.1 sqrt(k) (Bild 3.12-3.16)"
  duration: {value: 20.0, unit: s}
  robot: robot_appendix6.yaml
  gains: gains_paper.yaml
  plant: {structural_damping_factor: 0.0}
  controller: {law: "3.2"}
  trajectory:
    kind: constant
    theta_d: {value: [-45.0, 0.0], unit: deg}
  initial_state:
    theta: {value: [-90.0, 0.0], unit: deg}
