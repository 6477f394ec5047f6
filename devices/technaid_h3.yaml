# The Technaid Exo-H3 over its own CAN protocol (PCAN, 1 Mbit/s, standard ids, 100 Hz):
# the path controller runs on this PC and sends the H3 one torque setpoint frame (73)
# for its six joints every cycle; hips and knees of both legs in torque control, ankles
# with the motor disabled. docs/can.md §11 (what is set at start, what a fault does, the
# first-day checklist). The DBC (technaid_h3.dbc) is written by hilo-protocol from the ids
# and scaling of Technaid's public LGPL-2.1 ROS hardware interface for the H3.
#
# As shipped it talks to the simulated firmware's H3 personality on python-can's virtual
# bus (the virtual participant inside), in lock-step, with no hardware:
#   hilo-protocol +participant=S1 device=technaid_h3 protocol=quick
# On the real H3 through a PEAK adapter (python-can's pcan interface, or SocketCAN):
#   hilo-protocol +participant=S1 device=technaid_h3 realtime=true \
#     device.options.interface=pcan device.options.channel=PCAN_USBBUS1 \
#     device.options.simulated_firmware.enabled=false
name: technaid_h3
driver: can
rate_hz: 100                 # the H3's cycle
limits:
  max_stiffness: 400.0       # Nm/rad, every stiffness is clamped to [0, this]
  max_torque_nm: 40.0        # every torque command is clamped to ±this (the H3 takes whole Nm)
  # a joint state outside → fault, safe state; also the H3's own accepted angles, set at
  # start (MinAnglesAccepted / MaxAnglesAccepted, rounded inwards to whole degrees)
  hip_angle_deg: [-25.0, 100.0]   # the H3's own default range
  knee_angle_deg: [-20.0, 100.0]  # the H3's default is [0, 100]; the virtual participant reaches -7°
  max_velocity_deg_s: 1000.0
  state_timeout_s: 0.03      # the H3's host treats 20-30 ms of silence as a lost connection
  loop_timeout_s: 0.1        # host loop silent (stalled, crashed) this long → fault
  ramp_s: 1.0                # every trial (so every re-arm) ramps torque up over this long
options:
  interface: virtual         # pcan (PEAK's driver), socketcan (Linux, PEAK adapters too), ...
  channel: hilo-technaid-h3  # PCAN_USBBUS1 (pcan), can0 (socketcan)
  bitrate: 1000000           # the H3's PCAN_BAUD_1M
  fd: false
  bus_kwargs: {}
  database: technaid_h3.dbc
  # role → DBC message and frame id; the H3 has no Control, Fault, heartbeats or
  # emergency-stop frame (its enable is ControlType, below; its faults are in its state)
  messages:
    emergency_stop: null
    control: null
    sync: {name: SimSync, id: 0x7E0}   # SIMULATOR ONLY (lock-step); the real H3 streams
    fault: null
    host_heartbeat: null
    device_heartbeat: null
  signals:
    sync: {counter: Counter}
  # Several joints per frame (docs/can.md §11): the high-resolution status frames and the
  # six-joint command frames. The H3's joint order: right hip, knee, ankle, left hip, knee,
  # ankle; the driver's joints are the hips and knees.
  packed:
    joint_state:
      - {name: RightLegAngle, id: 50, signals: {right_hip.angle: Hip, right_knee.angle: Knee}}
      - {name: LeftLegAngle, id: 51, signals: {left_hip.angle: Hip, left_knee.angle: Knee}}
      - {name: RightLegVelocity, id: 52, signals: {right_hip.velocity: Hip, right_knee.velocity: Knee}}
      - {name: LeftLegVelocity, id: 53, signals: {left_hip.velocity: Hip, left_knee.velocity: Knee}}
      - {name: RightLegTorque, id: 54, signals: {right_hip.torque: Hip, right_knee.torque: Knee}}
      - {name: LeftLegTorque, id: 55, signals: {left_hip.torque: Hip, left_knee.torque: Knee}}
    cycle_end: {name: ExoStateFrame2, id: 59}   # the cycle's last status frame: write now
    # the exo state's failures (19 all joints blocked, 21-26 a joint's failure) → fault
    status: {name: ExoStateFrame2, id: 59, signal: State, faults: [19, 21, 22, 23, 24, 25, 26]}
    torque_command:
      - {name: TorqueSetpoint, id: 73, signals: {right_hip.torque: RightHip,
                                                 right_knee.torque: RightKnee,
                                                 left_hip.torque: LeftHip,
                                                 left_knee.torque: LeftKnee}}  # ankles: 0
    # at connect and at every re-arm: the H3's accepted angles from the envelope, then
    # the high-resolution stream (ankles keep the H3's defaults, their motors disabled)
    start:
      - {name: MinAnglesAccepted, id: 75, signals: {RightHip: hip_min, RightKnee: knee_min,
                                                    RightAnkle: -25, LeftHip: hip_min,
                                                    LeftKnee: knee_min, LeftAnkle: -25}}
      - {name: MaxAnglesAccepted, id: 80, signals: {RightHip: hip_max, RightKnee: knee_max,
                                                    RightAnkle: 25, LeftHip: hip_max,
                                                    LeftKnee: knee_max, LeftAnkle: 25}}
      - {name: CommunicationMode, id: 85, signals: {Mode: 3}}   # 3: high resolution
    # a trial starts: torque control (3) on hips and knees, ankles motor disabled (0)
    enable:
      - {name: ControlType, id: 71, signals: {RightHip: 3, RightKnee: 3, RightAnkle: 0,
                                              LeftHip: 3, LeftKnee: 3, LeftAnkle: 0}}
    # the end of every safe state, after TorqueSetpoint(0) on every joint: motor disabled
    # (no voltage to the motors) on all six joints
    disable:
      - {name: ControlType, id: 71, signals: {RightHip: 0, RightKnee: 0, RightAnkle: 0,
                                              LeftHip: 0, LeftKnee: 0, LeftAnkle: 0}}
  pacing: auto               # auto: lock-step with the simulated firmware, real time with realtime=true
  connect_timeout_s: 1.0     # the H3 must stream within this at start
  heartbeat_period_s: 0.1    # (no heartbeat frames on the H3; re-arm waits this long)
  heartbeat_timeout_s: 0.5
  isolation: auto
  rt_priority: 80
  cpu_affinity: null
  lock_memory: true
  sample_buffer: 4096
  deadline_s: null           # real time: the cycle's frames wait this long for each other
  # lock-step: the H3 has no sample counter, so a late answer cannot be told from a lost
  # one and is not asked for again — wait long before going on
  lockstep_wait_s: 0.25
  error_frame_limit: 20
  block_s: 1.0
  simulated_firmware:
    enabled: true            # false for the real H3 (then realtime=true is required)
    personality: technaid_h3 # the simulated device speaks the H3's protocol (§11)
    command_timeout_s: 0.1   # the simulated H3 zeroes torque without a setpoint this long
    host_heartbeat_timeout_s: 0.5   # ... and latches a fault when the host is silent this long
    rt_priority: 80
    faults:
      drop: 0.0
      drop_commands: 0.0
      duplicate: 0.0
      delay: 0.0
      delay_s: 0.0
      silent_after_s: null
      error_frames: 0.0
      seed: 0
