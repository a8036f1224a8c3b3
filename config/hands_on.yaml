# Hands-on guidance: d and orientation held, the clinician moves the probe along s.
robot:
  model: robots/miro.xml
  tool_frame: tool_tip
surface:
  mesh: phantoms/torso.obj
  units: m
  position: [0.55, 0.0, 0.0]   # mesh frame in the robot base frame (m)
  rpy: [0.0, 0.0, 0.0]
control:
  rate_hz: 3000
  stiffness: [0, 0, 1000, 50, 50]     # s1, s2 free (N/m), d (N/m), eps (Nm/rad)
  damping_ratio: 0.7
  free_damping: 5.0
  initial_mode: hands_on
  modes:
    hands_on: {force_n: 3.0, k_object: 3000}   # 3 N contact on silicone-like tissue
bus:
  transport: udp
  local: [127.0.0.1, 47001]
  peer: [127.0.0.1, 47002]
  key_file: ~/.config/meshimp/udp.key   # make it once: meshimp config key ~/.config/meshimp/udp.key
watchdog:
  missed_cycles: 3
