# CFU-Onboard on the robot: RPLIDAR S2 (serial), Vicon (UDP), VESC (CAN), Jetson AGX Orin.
# Units are SI. Every key is validated on load; `cfu-onboard check-config config/robot.yaml`.
# yaml-language-server: $schema=robot.schema.json
# (the keys: docs/config.md; every default: `cfu-onboard check-config --defaults`)
lidar:
  driver:
    port: /dev/rplidar          # udev rule for the CP2102 bridge (docs/jetson.md)
    scan_mode: null             # null = the device's typical mode (DenseBoost on an S2)
    motor_rpm: 600              # 10 Hz
  mount:                        # LiDAR pose in the robot frame (rear axle, x forward, y left)
    x_m: 0.20
    y_m: 0.0
    yaw_rad: 0.0
  stale_after_s: 0.25
  min_range_m: 0.15             # nearer: the body, the window or a cover (not mapped, not a return for the blind check)
  max_range_m: 12.0             # the local map's range; farther returns (to the driver's 30 m) still count as seen
pose:
  source: vicon
  vicon:
    host: 0.0.0.0               # the robot's interface on the Vicon network (or its address)
    port: 51001
    allowed_sources: [192.168.10.1]   # the Vicon PC (Tracker) only: set its address
    object_name: robot
  stale_after_s: 0.3
  jump_window_s: 0.2            # pose jumps are bounded over 0.2 s too: steps under the per-frame limit do not add up
  wheels_check: true            # the pose's motion against the wheels (VESC STATUS + steering sent; docs/safety.md)
  wheels_window_s: 0.5
  wheels_abs_m: 0.05            # + wheels_fraction x the wheels' path over the window
  wheels_fraction: 0.1
actuator:
  bus:
    interface: socketcan
    channel: can0
    bitrate: 500000
  actuator:
    protocol: vesc
    max_steer_rad: 0.5236
    max_speed_mps: 2.5
    max_reverse_speed_mps: 0.5  # backing up (recovery); the safety layer's limit is safety.max_reverse_speed_mps
    vesc:
      controller_id: 1
      throttle_mode: rpm
      erpm_per_mps: 4000.0      # calibrate: pole pairs x gear ratio x 60 / wheel circumference
      servo_gain_per_rad: 0.9   # calibrate: servo position per rad at the wheels (0.5 = centre)
      # The VESC's own timeout (App Settings > General, docs/jetson.md: set the same there). The deadman
      # thread re-sends the last frames every safety.deadman_refresh_s, so the VESC hears a frame every
      # 20 ms while the loop lives; when the process dies, freezes or the bus fails, it brakes 0.1 s later.
      timeout_s: 0.1
      # Timeout Brake Current (firmware default 0 A: it releases the motor and the car coasts 0.5-0.7 m
      # from 1 m/s). 20 A at current_per_mps2 5 A per m/s^2 is 4 m/s^2 (0.4 g: under the tyres' grip,
      # the plant's brake_decel_mps2), twice the controlled brake_current_a; keep it under the motor's
      # Motor Current Max Brake. Refused at 0 on the robot.
      timeout_brake_current_a: 20.0
      status_max_age_s: 0.2     # STATUS expected (VESC Tool: CAN status rate 50 Hz); older: "actuator: stale STATUS"
model:
  path: ""                      # "" = the shipped model, unrolled for the horizon (cfu/models/default/sampler_T20.onnx)
  session:
    intra_op_threads: 1          # the sampler graph is ~875 small nodes: a 2nd thread only syncs (cfu-bench-latency: 1.93-2.03x MPPI at 1, 2.23-2.29x at 2)
    trt_fp16: true
    trt_engine_cache_dir: /var/cache/cfu-onboard/trt
control:
  rate_hz: 10.0
  controller: cfu-mppi
  # The plan in its own process: the Orin has cores to spare, and the deadman thread then never waits
  # for the interpreter lock a plan holds (at load 4 on 2 cores: its frames 67-80 ms before the VESC's
  # timeout, against 4-38 ms with the plan in-process; docs/safety.md, benchmarks/bench_deadman.py).
  plan_process: true
  plan_steer_rate: true          # plans turn no faster than safety.max_steer_rate_radps, from the steering last sent
  goal_xy_m: [6.0, 4.0]
  goal_tolerance_m: 0.3
  mpc:
    budget: 2048
    horizon_s: 2.0               # 20 steps; the sampler was trained for 1.2 s (operational scaling)
    dt_s: 0.1
    cost:
      critics:                   # the paper's cost, and people's predicted positions (control.tracker)
        - {name: goal_distance, weight: 1.0}
        - {name: obstacle, weight: 100.0, params: {threshold: 0.35, penalty: 2000.0}}
        - {name: terminal, weight: 5.0}
        - {name: dynamic_obstacle, weight: 100.0, params: {margin_m: 0.5, penalty: 2000.0}}
  tracker: {enabled: true}       # people from the scans (cfu.tracking); their tracks feed the critic and safety.separation
safety:
  max_steer_rate_radps: 4.0
  max_speed_step_mps: 0.35
  max_reverse_speed_mps: 0.5    # backwards at most (0 = never); <= the actuator's, >= the VESC's 0.225 m/s floor
  direction_change_below_mps: 0.1  # a reversal waits at 0 until the measured |speed| is below this
  deadman_timeout_s: 0.2        # after a healthy loop's longest gap (checked at load); the last command lives this long at most
  deadman_refresh_s: 0.02       # the deadman re-sends the loop's frames (and repeats its brake) this often: 0.05 s before the VESC's 0.1 s timeout (checked at load)
  auto_rearm: false             # after a fault: fresh data AND `systemctl kill -s USR1 cfu-onboard`
  separation:                   # speed and separation near people (onboard.separation, docs/safety.md)
    reaction_s: 0.3             # a revolution, a cycle, the actuator
    brake_decel_mps2: 2.0
log:
  run_dir: /var/lib/cfu-onboard/last-run
  scan_decimation: 1
