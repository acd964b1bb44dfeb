# Sim-twin run: the MuJoCo twin serves franka-node's protocol and renders the camera.
mode: sim
robot: panda1
bus:
  anchor: tcp/127.0.0.1:7448
  lease_ms: 500
arm:
  endpoint: tcp/127.0.0.1:7447
  name: panda
camera:
  driver: twin
  name: front
  width: 640
  height: 480
  fps: 15
twin:
  # A twin-object task (`ecot-agent twin tasks` lists them all); the seed picks its layout.
  task: twin-object/cube_bowl
  physics_hz: 1000
  state_hz: 100
  seed: 0
  # The twin node's trajectory budget: franka-node's README value for short stops (the node's
  # own default is 0.5 m/s^2); configure the real node the same (docs/runbook.md).
  budget_accel_mps2: 1.5
policy:
  # The shipped twin ECoT policy (agent/reasoner/checkpoints/twin-v4, its MODEL_CARD.md) in
  # Fast ECoT's asynchronous mode; `--policy expert` runs the twin's scripted expert instead.
  kind: reasoner
  model: twin
  mode: fast-async
  engine: transformers
  rate_hz: 5.0
  action_ttl_s: 0.5
  # The action's rotation: `auto` holds the hand pointing down for a position-only checkpoint
  # (config.json "position_only": trained on --no-turn demonstrations), `policy` executes the
  # decoded rotation, `hold` always holds (README, "position-only").
  rotation: auto
  # An object the layout heads listed on each of the last 5 frames stays listed (at its last
  # box) while one of its kind is still seen: the cube a hand hides (README, "Remembering hidden objects").
  layout_memory_frames: 5
executor:
  rate_hz: 50.0
  arm_on_start: true   # sim only; a real arm is armed by the operator
logger:
  dir: runs
episodes:
  count: 1
  max_duration_s: 60.0
  max_steps: 150   # the evaluation's budget for one stage (agent/evaluation/plan.py)
