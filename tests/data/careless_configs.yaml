# Careless operators' slips, for tests/test_redteam_s15_config.py: in autonomous.yaml
# as it ships, old replaced by new (once) and tail appended; says: a regular expression
# the first line of `meshimp config check` must match (after "meshimp: error: ").
- id: rate-3
  old: 'rate_hz: 3000'
  new: 'rate_hz: 3'
  says: '^control\.rate_hz: 3 must be >= 100$'
- id: rate-3e6
  old: 'rate_hz: 3000'
  new: 'rate_hz: 3e6'
  says: '^control\.rate_hz: ''3e6'' is a string, not a number'
- id: rate-3.0e6
  old: 'rate_hz: 3000'
  new: 'rate_hz: 3.0e+6'
  says: '^control\.rate_hz: 3000000\.0 must be <= 4000$'
- id: d_max-mm
  old: "  position:"
  new: "  d_max: 20\n  position:"
  says: '^surface\.d_max: 20 must be <= 0\.5$'
- id: position-mm
  old: 'position: [0.55,'
  new: 'position: [550,'
  says: '^surface\.position\[0\]: 550 must be'
- id: d-mm
  old: 'hands_on: {d: -0.003}'
  new: 'hands_on: {d: -3}'
  says: '^control\.modes\.hands_on\.d: -3 must'
- id: amplitude-mm
  old: 'amplitude: 0.045, omega0: 0.12, d0: -0.003'
  new: 'amplitude: 45, omega0: 0.12, d0: -0.003'
  says: 'trajectory\.amplitude: 45 must be <= 0\.5$'
- id: bitrate-kbit
  tail: "  bitrate_nominal: 1000\n"
  says: '^bus\.bitrate_nominal: 1000 must be >= 10000$'
- id: gain-negative
  old: 'stiffness: [2500, 2500, 1000, 50, 50]'
  new: 'stiffness: [-2500, 2500, 1000, 50, 50]'
  says: '^control\.stiffness\[0\]: -2500 must be >= 0$'
- id: gain-nan
  old: 'stiffness: [2500, 2500, 1000, 50, 50]'
  new: 'stiffness: [.nan, 2500, 1000, 50, 50]'
  says: '^control\.stiffness\[0\]: nan is not a finite number'
- id: gain-inf
  old: 'stiffness: [2500, 2500, 1000, 50, 50]'
  new: 'stiffness: [2500, .inf, 1000, 50, 50]'
  says: '^control\.stiffness\[1\]: inf is not a finite number'
- id: damping-0
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  damping_ratio: 0"
  says: '^control\.damping_ratio: 0 must be > 0$'
- id: damping-5
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  damping_ratio: 5"
  says: '^control\.damping_ratio: 5 must be <= 2$'
- id: force-huge
  old: 'hands_on: {d: -0.003}'
  new: 'hands_on: {force_n: 400, k_object: 1000}'
  says: '^control\.modes\.hands_on\.force_n: 400 must be <= 40$'
- id: tau_max-frame
  tail: "watchdog:\n  tau_max: [400, 1, 1, 1, 1, 1, 1]\n"
  says: '^watchdog\.tau_max\[0\]: 400 must be <= 327$'
- id: wait_factor-0
  tail: "watchdog:\n  wait_factor: 0\n"
  says: '^watchdog\.wait_factor: 0 must be >= 1$'
- id: bridge-rate-sub-quantum
  tail: "watchdog:\n  tau_rate_max: [1, 1, 1, 1, 1, 1, 1]\n"
  says: '^watchdog\.tau_rate_max: .* below one torque quantum'
- id: ramp-0
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  ramp_time: 0"
  says: '^control\.ramp_time: 0 must be > 0$'
- id: mesh-directory
  old: 'mesh: phantoms/torso.obj'
  new: 'mesh: phantoms'
  says: '^surface\.mesh: not a regular file: .*phantoms$'
- id: model-missing
  old: 'model: robots/miro.xml'
  new: 'model: robots/kuka.xml'
  says: '^robot\.model: file not found: .*kuka\.xml$'
- id: model-a-mesh
  old: 'model: robots/miro.xml'
  new: 'model: phantoms/torso.obj'
  says: '^robot\.model: .*torso\.obj: unsupported robot format ''\.obj'''
- id: tool-frame-missing
  old: 'model: robots/miro.xml'
  new: "model: robots/miro.xml\n  tool_frame: tip"
  says: "^robot\\.tool_frame: .*miro\\.xml: no frame 'tip'; frames: "
- id: key-file-directory
  old: 'key_file: ~/.config/meshimp/udp.key'
  new: 'key_file: ~/.config/meshimp'
  says: '^bus\.key_file: not a regular file'
- id: unknown-top
  tail: "contorl: {rate_hz: 1}\n"
  says: 'careless\.yaml: unknown field\(s\) \[''contorl''\]; allowed: \[''robot'''
- id: unknown-control
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  rate: 1"
  says: '^control: unknown field\(s\) \[''rate''\]; allowed: \[''rate_hz'''
- id: unknown-mode-field
  old: 'hands_on: {d: -0.003}'
  new: 'hands_on: {dd: -0.003}'
  says: '^control\.modes\.hands_on: unknown field\(s\) \[''dd''\]'
- id: unknown-trajectory-field
  old: 'omega0: 0.12'
  new: 'omega: 0.12'
  says: '^control\.modes\.autonomous\.trajectory: unknown .* \[''omega''\]'
- id: unknown-mode
  old: 'hands_on: {d: -0.003}'
  new: 'hands-on: {d: -0.003}'
  says: '^control\.modes\.hands-on: unknown mode ''hands-on''; modes: \[''hands_on'''
- id: unknown-bus
  old: "  transport: udp"
  new: "  transprt: udp"
  says: '^bus: unknown field\(s\) \[''transprt''\]'
- id: key-int
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  1: 2"
  says: '^control: key 1; keys are field names \(strings\)$'
- id: key-null
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  ~: 2"
  says: '^control: key None; keys are field names \(strings\)$'
- id: key-bool
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  true: 2"
  says: '^control: key True; keys are field names \(strings\)$'
- id: recursive-alias
  tail: "emulator:\n  hand: &h [*h]\n"
  says: '^emulator\.hand\[0\]: \[\[\[\.\.\.\]\]\]; expected a mapping$'
- id: two-documents
  tail: "---\nrobot: {}\n"
  says: 'careless\.yaml: not valid YAML: expected a single document'
- id: tab-indent
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n\tramp_time: 1"
  says: 'careless\.yaml: not valid YAML: .*''\\t'''
- id: a-date
  old: 'rate_hz: 3000'
  new: 'rate_hz: 2001-12-14'
  says: '^control\.rate_hz: datetime\.date\(2001, 12, 14\) is not a finite'
- id: octal
  old: 'rate_hz: 3000'
  new: 'rate_hz: 03000'
  says: 'careless\.yaml:8: 03000 reads as an octal number'
- id: base-60
  old: 'rate_hz: 3000'
  new: 'rate_hz: 50:00'
  says: 'careless\.yaml:8: 50:00 reads as a base 60 number'
- id: bool-word
  old: 'initial_mode: autonomous'
  new: 'initial_mode: no'
  says: 'careless\.yaml:10: no reads as a boolean'
- id: key-twice
  old: 'rate_hz: 3000'
  new: "rate_hz: 3000\n  rate_hz: 3000"
  says: '^control: rate_hz given twice \(lines 8 and 9\)'
