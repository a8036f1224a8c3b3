# meshimp demo: emulator + service over UDP loopback in lockstep, the seed's Lissajous
# (eq. 23: 45 mm, omega0 = 0.12 1/s) at a negative distance. `meshimp demo` fills in a
# fresh key and free ports; paths are relative to this directory.
robot: {model: robots/miro.xml}
surface: {mesh: phantoms/torso.obj, position: [0.55, 0.0, 0.0]}
control:
  rate_hz: 3000          # the seed's rate; lockstep
  stiffness: [2500, 2500, 1000, 50, 50]
  initial_mode: autonomous
  modes:
    autonomous:
      trajectory: {type: lissajous, amplitude: 0.045, omega0: 0.12, d0: -0.004}
bus: {transport: udp, local: [127.0.0.1, 47001], peer: [127.0.0.1, 47002], key_file: demo.key}
# lockstep: the wall-clock waits are generous (seq gaps check arm time)
watchdog: {missed_cycles: 3, wait_factor: 300, overrun_budget: 0.01}
emulator: {timing: lockstep, wait_s: 0.1, t_wd: 0.01, k_object: 3000, d_object: 30}
