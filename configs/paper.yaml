# The paper's simulations (control.md section 6): the linear model with the worked-default
# coefficients, an exact position sensor, 1 kHz. SI units.
axis:
  coefficients: {A: 1.087e-4, B: 9.44e-3, C: 0.672, K1: 8.83e-6, K2: 5.09e-3}
  pressure_sensors: false
  sensor: {resolution: 0.0, noise: 0.0, pressure_resolution: 0.0, pressure_noise: 0.0}
controller:
  kind: mdsc
simulator:
  plant: linear
  sensor: {resolution: 0.0, noise: 0.0, pressure_resolution: 0.0, pressure_noise: 0.0}
loop:
  period: 0.001
