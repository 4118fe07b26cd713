# Two water columns released from opposite ends of a tank collide in the middle,
# around a box obstacle on the floor.
simulation:
  duration: 1.6
  dt: 0.004
  iterations: 4
  precision: float32
  backend: auto

fluid:
  spacing: 0.02
  rest_density: 1000.0
  block:
    - min: [0.0, 0.0, 0.0]
      max: [0.3, 0.5, 0.4]
    - min: [1.3, 0.0, 0.0]
      max: [1.6, 0.5, 0.4]

physics:
  gravity: [0.0, -9.81, 0.0]
  relaxation: 0.01
  viscosity:
    xsph: 0.01

domain:
  min: [0.0, 0.0, 0.0]
  max: [1.6, 0.8, 0.4]
  restitution: 0.0
  friction: 0.1

obstacle:
  - type: box
    min: [0.7, 0.0, 0.1]
    max: [0.9, 0.15, 0.3]

output:
  path: double_dam_break.h5
  fps: 25

render:
  color_by: speed
  camera: iso
