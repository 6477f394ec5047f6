# An Exo-H3-class exoskeleton over CAN: the path controller runs on this PC at rate_hz
# and sends a torque command per joint for every joint-state frame (docs/can.md).
#
# As shipped it talks to a SIMULATED firmware node on python-can's virtual bus (the
# virtual participant inside), so the whole protocol runs over CAN with no hardware:
#   hilo-protocol +participant=S1 device=exo_h3 protocol=quick
# For the real device (socketcan shown; pcan, kvaser, vector, ... work the same):
#   hilo-protocol +participant=S1 device=exo_h3 realtime=true \
#     device.options.interface=socketcan device.options.channel=can0 \
#     device.options.simulated_firmware.enabled=false
# The message layout is hilo-protocol's documented generic one (exo_h3.dbc), not the
# manufacturer's: edit the ids below and the DBC's fields, or point `database` at your
# own DBC and map its names under `messages` and `signals` — no code changes.
name: exo_h3
driver: can
rate_hz: 100                 # the paper's 100 Hz; the host loop runs up to 2 kHz
limits:
  max_stiffness: 400.0       # Nm/rad, every stiffness is clamped to [0, this]
  max_torque_nm: 40.0        # every torque command is clamped to ±this
  hip_angle_deg: [-40.0, 120.0]   # a joint state outside → fault, safe state
  knee_angle_deg: [-20.0, 120.0]
  max_velocity_deg_s: 1000.0
  state_timeout_s: 0.1       # no joint state for this long → fault, safe state
  loop_timeout_s: 0.1        # host loop silent (stalled, crashed) this long → fault
  ramp_s: 1.0                # every trial (so every re-arm) ramps torque up over this long
options:
  interface: virtual         # python-can interface: virtual, socketcan, pcan, kvaser, vector, ...
  channel: hilo-exo-h3       # e.g. can0 (socketcan), PCAN_USBBUS1 (pcan), 0 (kvaser, vector)
  bitrate: 1000000
  fd: false
  bus_kwargs: {}             # extra can.Bus arguments, e.g. {app_name: CANalyzer} for vector
  database: exo_h3.dbc       # absolute, or relative to the working folder or devices/
  # joint → joint id: its state frame is messages.joint_state.id + id, its command
  # messages.torque_command.id + id; or give both ids: {state_id: 0x281, command_id: 0x301}
  joints: {left_hip: 1, left_knee: 2, right_hip: 3, right_knee: 4}
  # role → DBC message and frame id (null switches an optional role off)
  messages:
    emergency_stop: {name: EmergencyStop, id: 0x001}
    control: {name: Control, id: 0x010}
    sync: {name: Sync, id: 0x080}          # lock-step only; null for a streaming device
    fault: {name: Fault, id: 0x081}
    joint_state: {name: JointState, id: 0x180}
    torque_command: {name: TorqueCommand, id: 0x200}
    host_heartbeat: {name: HostHeartbeat, id: 0x700}
    device_heartbeat: {name: DeviceHeartbeat, id: 0x701}
  # role → field → DBC signal (null: the device has no such field)
  signals:
    joint_state: {angle: Angle, velocity: Velocity, torque: Torque, counter: Counter,
                  enabled: Enabled, faulted: Faulted, estopped: EStopped}
    torque_command: {torque: Torque, counter: Counter, enable: Enable}
    control: {enable: Enable, clear_fault: ClearFault}
    sync: {counter: Counter}
    fault: {code: Code, joint: JointId, detail: Detail}
    emergency_stop: {source: Source}
    host_heartbeat: {state: State}
    device_heartbeat: {state: State}
  pacing: auto               # auto: lock-step with the simulated firmware, real time with realtime=true
  connect_timeout_s: 1.0     # the device must be heard within this at start
  heartbeat_period_s: 0.1
  heartbeat_timeout_s: 0.5   # no device heartbeat this long → fault
  # The host loop's process (docs/can.md §10). auto: in real time the loop runs in a
  # process of its own (the simulated firmware in another), in lock-step as a thread.
  isolation: auto            # auto | process | thread
  rt_priority: 80            # SCHED_FIFO priority of the loop's process (1-99); 0: normal
  cpu_affinity: null         # CPUs the loop's process runs on, e.g. [1]; null: any
  lock_memory: true          # mlockall: the loop's memory is never paged out
  sample_buffer: 4096        # samples on their way to the engine; beyond, dropped (counted)
  deadline_s: null           # real time: a sample's frames wait this long for each other (null: half a period)
  lockstep_wait_s: 0.02      # lock-step: how long to wait for a lost frame before going on
  error_frame_limit: 20      # more error frames than this within 1 s → fault
  block_s: 1.0               # samples reach the engine (console, recorder) in blocks this long
  simulated_firmware:
    enabled: true            # false for real hardware (then realtime=true is required)
    command_timeout_s: 0.1   # the device zeroes torque without a command this long
    host_heartbeat_timeout_s: 0.5
    rt_priority: 80          # its process's SCHED_FIFO priority (isolated loop); 0: normal
    faults:                  # injected faults, for rehearsing failures (docs/can.md)
      drop: 0.0              # probability that a frame the device sends is lost
      drop_commands: 0.0     # probability that a frame the device receives is lost
      duplicate: 0.0         # probability that a frame the device sends goes twice
      delay: 0.0             # probability that a frame the device sends is delayed ...
      delay_s: 0.0           # ... by this long
      silent_after_s: null   # device time after which it says nothing at all
      error_frames: 0.0      # probability per period of an error frame
      seed: 0
