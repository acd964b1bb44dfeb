# Real cell: franka-node on the real-time PC drives the Panda; a RealSense D455 on this PC.
# Validate with `ecot-agent config check configs/real.yaml` (no robot needed), then
# `ecot-agent preflight --config configs/real.yaml` with the cell powered. See docs/runbook.md.
mode: real
robot: panda1
bus:
  mode: peer
  anchor: tcp/127.0.0.1:7448
  lease_ms: 500
  # Multi-host (reasoning worker on a GPU host): also connect to the robot PC's router
  #   connect: [tcp/127.0.0.1:7450]
  # and run `ecot-agent router --zenoh-config configs/zenoh/robot-pc-router.json5`.
arm:
  # franka-node on the RT PC (its [[arm]] name and Zenoh listener).
  endpoint: tcp/172.16.0.2:7447
  name: panda
  connect_timeout_s: 5.0
camera:
  driver: realsense
  name: front
  # The D455's usual mode for color + aligned depth (USB 3 needed).
  width: 640
  height: 480
  fps: 30
  depth: true
  encoding: jpeg
  jpeg_quality: 90
  # `ecot-agent devices` lists the serials; "" opens the only camera present.
  serial: ""
policy:
  kind: reasoner
  rate_hz: 5.0
  action_ttl_s: 0.5
  # A local checkpoint directory (HF layout), copied to this PC: no download at run time.
  model: /opt/ecot/models/ecot-openvla-7b-bridge
  engine: vllm
  mode: fast-async
  unnorm_key: bridge_orig
  device: cuda
executor:
  rate_hz: 50.0
  max_velocity_mps: 0.25
  # The control loop's SCHED_FIFO priority (the unit grants LimitRTPRIO=49); 0 turns it off.
  realtime_priority: 20
  # Never true on a real arm: a person arms it with `ecot-agent arm`.
  arm_on_start: false
safety:
  # No valid action for this long: stop and disarm (deoxys, polymetis: about 1 s of silence).
  stop_after_s: 1.0
  # MEASURE THIS CELL: the TCP box in the robot's base frame, clear of the table and fixtures.
  workspace_min_m: [0.30, -0.35, 0.02]
  workspace_max_m: [0.75, 0.35, 0.55]
  max_speed_mps: 0.25
logger:
  dir: runs
episodes:
  count: 1
  max_duration_s: 120.0
