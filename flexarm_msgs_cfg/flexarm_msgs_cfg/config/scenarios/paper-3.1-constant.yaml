scenario:
  name: paper-3.1-constant
  description: "Law 3.1, step to theta_d = [-45, 0] deg (3.51), damped arm (Bild 3.2-3.6)"
  duration: {value: 20.0, unit: s}
  robot: robot_appendix6.yaml
  gains: gains_paper.yaml
  plant: {structural_damping_factor: 0.1}
  controller: {law: "3.1"}
  trajectory:
    kind: constant
    theta_d: {value: [-45.0, 0.0], unit: deg}
  initial_state:
    theta: {value: [-90.0, 0.0], unit: deg}
