# pneuservo default rig config. SI units throughout: m, s, Pa (abs unless noted), N, kg, K.
# axis: what the controller believes about the axis (docs/axis.md). The simulated rig, the truth,
# is simulator.nonlinear and simulator.sensor: the same keys, and by default the same values.
axis:
  cylinder: {bore: 0.032, rod: 0.012, stroke: 0.300, dead_volume_1: 5.0e-6, dead_volume_2: 5.0e-6, mass: 1.0}
  K_v: 40.0
  coulomb: 8.0
  breakaway: 12.0
  p_supply: 7.0e5
  regulator_tau: 0.030
  p10: 3.0e5
  K_Ca: 5.0e-8
  K_Cb: 5.0e-8
  T0: 293.0
  R: 287.0
  k: 1.4
controller:
  kind: mdsc
  limits: {u_min: -6.0e5, u_max: 6.0e5}
simulator:
  plant: nonlinear
loop:
  period: 0.001
