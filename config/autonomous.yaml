# Autonomous scan: the seed's Lissajous (eq. 23) at a negative distance, then a raster.
robot:
  model: robots/miro.xml
surface:
  mesh: phantoms/torso.obj
  position: [0.55, 0.0, 0.0]
control:
  rate_hz: 3000
  stiffness: [2500, 2500, 1000, 50, 50]   # seed Table I, III-A (eps in Nm/rad here)
  initial_mode: autonomous
  modes:
    autonomous:
      trajectory: {type: lissajous, amplitude: 0.045, omega0: 0.12, d0: -0.003}
    hands_on: {d: -0.003}
    teleop: {d: -0.003, v_max: 0.03, deadman: 0.2}
    mesh_ff:
      feedforward_n: 2.0
      trajectory: {type: lissajous, amplitude: 0.045, omega0: 0.12, d0: 0.0}
    cartesian_ff:
      feedforward_n: 2.0
      cartesian_stiffness: [2500, 2500, 0, 50, 50, 50]   # seed Table I, III-B1
      trajectory: {type: lissajous, amplitude: 0.045, omega0: 0.12, d0: 0.0}
bus:
  transport: udp
  local: [127.0.0.1, 47001]
  peer: [127.0.0.1, 47002]
  key_file: ~/.config/meshimp/udp.key
