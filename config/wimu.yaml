# wimu_ros parameters, with the WIMU paper's Table I defaults.
# Use: ros2 run wimu_ros <node> --ros-args --params-file config/wimu.yaml
# `/**` applies to every node; node sections override it.
/**:
  ros__parameters:
    # sensors: 'NODE_ID:NAME'. NODE_ID is the TinyOS AM source address;
    # NAME makes the topics /wimu/NAME/... and the frame_id.
    sensors: ["1:upper_arm", "2:forearm"]
    # orientation method: paper | ecompass | fused (fused needs a gyro)
    method: ecompass

wimu_driver:
  ros__parameters:
    # Rs = Rt: sample and transmission rate of every sensor (Hz). The orientation node
    # measures each sensor's rate from its stamps; its own rate_hz (default 0: measure
    # only) is an expected rate it warns about when the stamps are more than 5 % off
    rate_hz: 20.0
    # where the bytes come from: serial | sf | sim | shimmer3
    source: serial
    # packet protocol (core/protocols.py): auto = the source's (wimu; shimmer3 for source
    # shimmer3) | wimu | simple_accel_gyro | shimmer3
    protocol: auto
    # source shimmer3: one Bluetooth serial port per Shimmer3 unit, 'PORT:NAME'
    # (bind each unit first: sudo rfcomm bind N <MAC>; see README "Shimmer3 units")
    shimmer3_ports: ["/dev/rfcomm0:upper_arm", "/dev/rfcomm1:forearm"]
    # source shimmer3: seconds to wait for an ack or response (doubles after a failure, up to 8)
    shimmer3_timeout: 1.0
    port: /dev/ttyUSB0
    baud: 115200
    sf_host: 127.0.0.1
    sf_port: 9002
    # payload layout file (config/layouts/*.yaml); empty = the protocol's own
    layout: ""
    # folder of calibration files sensor_<id>.yaml; empty or missing file = Shimmer2r defaults
    # (Shimmer3: <id> = the unit's place in shimmer3_ports, 1..; the file must say
    # domain: device, it applies on top of the unit's own calibration)
    calibration_dir: ""
    # accelerometer range of the Shimmer2r defaults: 1.5g | 6g
    accel_range: 1.5g
    # WARN on /diagnostics when a sensor's RSSI falls below this (dBm)
    rssi_warn_dbm: -85
    # STALE on /diagnostics after this many seconds without a packet
    stale_timeout: 2.0
    # stamps: receive (host time at arrival) | packet (from packet number and rate)
    stamp_source: receive
    # a node id not in `sensors`: publish (as sensor_<id>) | drop
    unknown_sensors: publish
    # M = 2: sensors in the network (paper Table I); one WARN if fewer have been heard
    # stale_timeout s after the start (0: no check)
    expected_sensors: 2
    # write the raw packets to this bag as well (empty = off)
    raw_bag: ""
    # source sim: the built-in simulated arm's movement protocol, speed (slow | fast) and
    # whether its sensors have a gyroscope (AM type 0x81)
    sim_protocol: free
    sim_speed: slow
    sim_gyro: false

wimu_orientation:
  ros__parameters:
    # expected sample rate (Hz): each sensor's rate is measured from its stamps and used;
    # a WARN when this one is more than 5 % off (0: measure only)
    rate_hz: 0.0
    # N: samples averaged by the paper and ecompass methods
    history_size: 5
    # Theta: magnetic inclination used by the paper's yaw equation (deg)
    magnetic_inclination_deg: 41.0
    # settings of the fused method (VQF):
    #   auto:    shimmer for the WIMU sensors (`sensors`), default for `prefixes`
    #   shimmer: tuned for arm motion, gyro sampled at the instant, as the Shimmer2r's
    #            analog gyro (WIMU sensors, the simulator)
    #   default: the same for a gyro whose reading is the mean rate over each interval
    #            (most digital IMUs, e.g. read through `prefixes`)
    #   vqf:     the vqf package's own defaults
    #   large_bias: default with the gyro bias estimate up to 6 deg/s (VQF's clip is 2):
    #            gyros with a larger bias, learned at rest (hold still at the start)
    fused_preset: auto
    # the accelerometers' range per axis (g) when known (fused): a reading within 2 % of it
    # counts as clipped from the first and is not used for the tilt (only such readings);
    # 0: unknown, a clip is found as an axis reading the same extreme beyond 1.5 g three times
    accel_range_g: 0.0
    # SI calibration files or folders for the topics read (domain: si, from
    # `wimu calibrate --method ellipsoid --from-bag BAG --prefix P --out FILE`); each applies
    # to the sensor its `sensor` field names, or to the only sensor; a counts-domain file
    # (raw packets: the driver's calibration_dir) is refused
    calibration: [""]
    # read these namespaces instead of wimu/<name> (any REP 145 IMU), e.g. ["/imu"]
    prefixes: [""]
    # joint constraints (method fused): the child's heading from the joint, not its
    # magnetometer; B's imu/data is then in A's heading frame. Entries
    # "/A:/B:hinge[:AX,AY,AZ[:BX,BY,BZ]]" or "/A:/B:elbow[:FX,FY,FZ[:PX,PY,PZ]]"
    # (axes in A's, then B's sensor frame; omitted: estimated from the motion), or
    # "/A:/B:ball" (no axes: the two sensors' relative magnetometer heading)
    constraints: [""]
    # elbow: the arm chain with the elbow constraint (upper_arm -> forearm); "" none;
    # with trunk_sensor among the sensors the upper arm hangs from it by a ball joint
    # (the two sensors' relative magnetometer heading where both fields are clean)
    constraint: ""
    # magfree: 6D per sensor + constraint; combined: the magnetometer where the field
    # passes the norm and dip checks and the constraint does not see the heading
    constraint_mode: magfree
    # s: hold the chain's start samples until every joint's heading is established (at most
    # this long), then publish them with it; a posture held at the start (wimu_joint_angles'
    # reference_window) is then captured in the right heading; 0 = publish at once
    constraint_hold: 0.0
    # the sensors of `constraint: elbow` (as the joint_angles node's)
    shoulder_sensor: upper_arm
    elbow_sensor: forearm
    trunk_sensor: trunk
    # rpy topics (the paper's pitch, yaw, roll): auto (only for method paper) | always | never
    publish_rpy: auto

wimu_joint_angles:
  ros__parameters:
    side: right
    shoulder_sensor: upper_arm
    elbow_sensor: forearm
    # trunk (sternum) sensor, e.g. "3:trunk" in the driver's sensors: once heard, shoulder
    # angles are relative to the thorax (exact and isb); a trunk silent for trunk_timeout s
    # leaves them relative to magnetic north again; "" = none
    trunk_sensor: trunk
    trunk_timeout: 1.0
    # chain configuration (segments, their sensors, joints; e.g. a hand sensor and the
    # wrist, see README "Configuring a chain"); "" = the arm of the three sensors above
    chain: ""
    # auto (paper for method paper, else exact) | paper | exact | isb
    definition: auto
    # where the sensors publish (<namespace>/<sensor>/...); relative to the node namespace
    namespace: wimu
    # 0: update on every packet with the other sensor's latest sample (the paper);
    # > 0: only when the two samples are at most this many seconds apart
    max_skew: 0.0
    # mounting alignment (exact and isb definitions): each sensor's rotation off its
    # segment, from a posture held still. File read at start if it exists, written by
    # every capture; empty = none
    mounting_file: ""
    # joint angles (deg, exact definition) of that posture, one per joint angle of the
    # chain (the arm: 5; with config/chains/arm_hand.yaml: 7, the wrist's two last); all 0:
    # arm hanging at the side, elbow and wrist straight, in any chain
    reference_posture_deg: [0.0, 0.0, 0.0, 0.0, 0.0]
    # direction the subject faces then (deg CCW from magnetic north), or estimate it
    reference_heading_deg: 0.0
    reference_estimate_heading: false
    # capture over [t0, t1) s after the first output (held at the session start);
    # [0.0, 0.0] = only on request: ros2 service call /wimu_joint_angles/capture_reference
    # std_srvs/srv/Trigger (uses the last reference_duration s)
    reference_window: [0.0, 0.0]
    reference_duration: 1.0
    # refuse a capture when a sensor moved more than this (RMS, deg)
    reference_max_motion_deg: 3.0

wimu_simulator:
  ros__parameters:
    # the simulated sensor network (wimu demo starts it; ros2 run wimu_ros simulator ...)
    # device: tinyos = a WIMU base station writing TinyOS frames to one pty (the driver's
    # source serial, port = the pty; `wimu demo --sensors wimu`); shimmer3 = one simulated
    # Shimmer3 unit per sensor, a pty each (the driver's source shimmer3; `wimu demo
    # --sensors shimmer3`); port_file then lists 'PORT:NAME' lines for shimmer3_ports
    device: tinyos
    port_file: ""
    # movement protocol: elevation | direction | rotation | flexion | pronation | free |
    # static | cycle (all five sweeps in turn); speed slow | fast
    protocol: cycle
    speed: slow
    rate_hz: 20.0
    # seconds to simulate; 0 = forever (the protocol loops)
    duration: 0.0
    seed: 0
    side: right
    # gyro packets (AM type 0x81) instead of accel + mag (0x80)
    gyro: false
    # number of sensors (1 upper arm, 2 forearm, copies up to 20); overrides /** sensors
    sensors: 2
    # inclination of the simulated earth field (deg)
    magnetic_inclination_deg: 41.0
    # play the session this many times faster than real time (tests)
    time_scale: 1.0
    # what real labs have (device tinyos): field clean | disturbed, soft tissue wobble
    # (RMS deg), straps none | random | DEG, trunk none | still | turning | walking
    field: clean
    soft_tissue_deg: 0.0
    strap: none
    trunk: none
    # seconds the arm holds its start posture (-1: the speed's default)
    start_rest: -1.0

wimu_calibrate:
  ros__parameters:
    # the calibrate node takes the options of `wimu calibrate` as parameters (node_id: one
    # id or a list; empty = 1); method overrides /** method
    method: minmax
    source: serial
    port: /dev/ttyUSB0
    baud: 115200
    sf_host: 127.0.0.1
    sf_port: 9002
    layout: ""
    calibration_dir: "."
    out: ""
    samples_per_pose: 100
    window: 20
    still_std: 4.0
    samples: 1200
    min_coverage: 0.6
    field_strength: 4.5e-05
    inclination: 41.0
    accel_range: 1.5g
    from_bag: ""
    prefix: ""
    on_device: false
    timeout: 5.0
    rate: 51.2
