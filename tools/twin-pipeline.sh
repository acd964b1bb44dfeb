#!/usr/bin/env bash
# The twin policy's research pipeline, end to end and resumable (docs/training.md, sessions
# 21-30): the expert's recordings, the conv tower with its layout heads, the decoder on the
# frozen tower, the relation and stage heads, the free-running check and the closed loop.
# Its DATA_DIR/dec/export, from session 29's run, is twin-v2. Session 31's stages, not in the
# default ones: `record-hover` records the same episodes (but descent-b75) with the recorder's
# --hover-labels (sim_twin/annotate.py), and `finetune` starts from twin-v2 and fits its decoder
# and heads to them, into DATA_DIR/dec3/export. Session 41's: `record-hand` records
# twin-v2's sets (but descent-b75) with --step-hand-labels (MOVE names the hand only on the step
# whose action changes it), and `finetune-hand` fits twin-v2's decoder and heads to them (its
# tower frozen), into DATA_DIR/dech/export: twin-v3. Session 43's: `record-dagger` records the
# shipped twin-v3's own rollouts under `ecot` (the expert's action executed on 30 % of the
# steps), relabelled by the expert with --step-hand-labels, and `finetune-dagger` fits twin-v3's
# decoder and heads to record-hand's sets with the rollouts added, into DATA_DIR/decd/export;
# `record-dagger2` and `finetune-dagger2` are the second round, decd's rollouts (16 a suite)
# added, into DATA_DIR/decd2/export. Session 44's: `record-grasp` records record-hand's
# training sets and twin-v3's rollouts (as record-dagger's) with the expert closing the hand
# within GRASP_XY_M (1.5 cm) of the object's centre (`--grasp-xy-m`), and `finetune-grasp`
# fits twin-v3's decoder and heads to them, into DATA_DIR/decg/export: twin-v4. `loop` scores
# LOOP_CKPT (default DATA_DIR/dec/export).
#
#   tools/twin-pipeline.sh DATA_DIR [STAGE...]   # stages: record tower decoder relation stage check loop
#   tools/twin-pipeline.sh DATA_DIR record-hover finetune
#   tools/twin-pipeline.sh DATA_DIR record-hand record-dagger finetune-dagger record-dagger2 finetune-dagger2
#   tools/twin-pipeline.sh DATA_DIR record-hand record-grasp finetune-grasp
#   LOOP_EPISODES=10 LOOP_CKPT=DATA_DIR/decd2/export LOOP_OUT=loop-decd2 tools/twin-pipeline.sh DATA_DIR loop
#
# The recordings and training runs skip what is already done (a recording moves into place only
# when complete, a training run resumes from its state.pt), so after a crash or a restart with the
# disk kept the same command carries on; the head fits (seconds) and the checks are redone. A
# finished training run is marked done (DATA_DIR/RUN/done): delete its directory to train it
# again with other steps. The closed loop runs the checkpoint with whatever heads were fitted
# into it (session 28's loop: stages up to `relation`) into DATA_DIR/$LOOP_OUT. Figures land
# in DATA_DIR/*.json, *.txt and DATA_DIR/pipeline.log.
# Knobs (environment): TOWER_STEPS (2400), DECODER_STEPS (1200), WORKERS (2), LOOP_EPISODES (2),
# LOOP_OUT (dec-cl), LOOP_CKPT (DATA_DIR/dec/export), FINETUNE_STEPS (the finetune-* stages',
# 500), DAGGER_EPISODES (record-dagger's and record-grasp's, a suite: 8), DAGGER2_EPISODES
# (record-dagger2's: 16), GRASP_XY_M (record-grasp's, 0.015).
set -euo pipefail
cd "$(dirname "$0")/.."

D=${1:?usage: tools/twin-pipeline.sh DATA_DIR [record|tower|decoder|relation|stage|check|loop ...]}
shift
STAGES=${*:-record tower decoder relation stage check loop}
for stage in $STAGES; do
  case $stage in
    record|tower|decoder|relation|stage|check|loop|record-hover|finetune|record-hand|finetune-hand|record-dagger|finetune-dagger|record-dagger2|finetune-dagger2|record-grasp|finetune-grasp)
      ;;
    *) echo "unknown stage '$stage' (record tower decoder relation stage check loop" \
            "record-hover finetune record-hand finetune-hand record-dagger finetune-dagger record-dagger2" \
            "finetune-dagger2 record-grasp finetune-grasp)" >&2
       exit 2 ;;
  esac
done
TOWER_STEPS=${TOWER_STEPS:-2400}
DECODER_STEPS=${DECODER_STEPS:-1200}
WORKERS=${WORKERS:-2}
LOOP_EPISODES=${LOOP_EPISODES:-2}
LOOP_OUT=${LOOP_OUT:-dec-cl}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$D"
LOG="$D/pipeline.log"
say() { echo "[$(date '+%F %T')] $*" | tee -a "$LOG"; }

# record NAME ARGS...: an expert recording, written beside its place and moved in when complete.
record() {
  local name=$1; shift
  if [ -d "$D/$name" ]; then say "record $name: there"; return; fi
  rm -rf "$D/$name.partial"
  say "record $name: $*"
  python -m sim_twin.record --suite all --workers "$WORKERS" --no-progress --no-turn \
    --out "$D/$name.partial" "$@" >>"$LOG" 2>&1
  mv "$D/$name.partial" "$D/$name"
}

# train RUN ARGS...: a training run, resumed where its state.pt is; done when its export is.
train() {
  local run=$1; shift
  if [ -f "$D/$run/export/config.json" ] && [ -f "$D/$run/done" ]; then
    say "train $run: there"; return
  fi
  local resume=()
  [ -f "$D/$run/state.pt" ] && resume=(--resume)
  say "train $run ${resume[*]}"
  python -m agent.training --out "$D/$run" --no-progress --ckpt-every 100 "${resume[@]}" "$@" \
    >>"$LOG" 2>&1
  touch "$D/$run/done"
}

# from_history NAME COMMIT [DIR]: the checkpoint agent/reasoner/checkpoints/NAME as COMMIT has
# it, out of this repository's own history (no download), into DATA_DIR/DIR (default NAME);
# prints its path.
from_history() {
  local name=$1 commit=$2 dir="$D/${3:-$1}"
  if [ ! -f "$dir/agent/reasoner/checkpoints/$name/config.json" ]; then
    rm -rf "$dir" && mkdir -p "$dir"
    git archive "$commit" "agent/reasoner/checkpoints/$name" | tar -x -C "$dir"
  fi
  echo "$dir/agent/reasoner/checkpoints/$name"
}
# The tower starts from twin-v1, the first shipped checkpoint, which twin-v2 replaced in the
# tree; `finetune` starts from twin-v2 as committed before session 31.
twin_v1() { from_history twin-v1 f863741; }
twin_v2() { from_history twin-v2 68d48d5; }
# twin-v2 as last shipped (with "position_only"), which twin-v3 replaced in the tree.
twin_v2_last() { from_history twin-v2 2811b090e4df92c305ca68b81fcfa66c6f5f38fb twin-v2-last; }
# twin-v3 as last shipped, which twin-v4 (finetune-grasp's decg) replaced in the tree.
twin_v3() { from_history twin-v3 c5320a0d98c0072a5e945d77eb2c39027b82bb47; }

TRAIN="$D/descent-b25,$D/descent-b75,$D/downfirst-a15,$D/downfirst-a35"
TRAIN3="$D/descent-b25h,$D/downfirst-a15h,$D/downfirst-a35h"  # finetune's (no descent-b75)
TESTS3="$D/descentw-testh,$D/downfirst-testh"
TRAINH="$D/descent-b25s,$D/downfirst-a15s,$D/downfirst-a35s"  # finetune-hand's
TESTSH="$D/descentw-tests,$D/downfirst-tests"
TESTS="$D/descentw-test,$D/downfirst-test"
CKPT="$D/dec/export"
LOOP_CKPT=${LOOP_CKPT:-$CKPT}

# finetune_hand RUN INIT DATA [HEADS_DATA]: INIT's decoder trained on DATA (its tower frozen;
# twin-v3's flags), then the relation and stage heads refitted on HEADS_DATA (record-hand's
# sets), into DATA_DIR/RUN/export.
finetune_hand() {
  local run=$1 init=$2 data=$3 heads_data=${4:-$TRAINH}
  train "$run" --data "$data" --steps "${FINETUNE_STEPS:-500}" --init-from "$init" \
    --vision-stem conv --freeze-vision --image-pos --order gripper-first --gripper-points 1 \
    --shift-px 5 --shift-labels --proprio --lr 3e-4 --warmup 30 --side-weight 5 \
    --relation-weight 5 --side-flip 0.5 --side-flip-full
  say "relation and stage heads into $D/$run/export"
  python -m agent.training.relation --data "$heads_data" --checkpoint "$D/$run/export" \
    --test "$TESTSH" --no-progress >>"$LOG" 2>&1
  python -m agent.training.stage --data "$heads_data" --checkpoint "$D/$run/export" \
    --test "$TESTSH" --no-progress >"$D/stage-fit-$run.json" 2>>"$LOG"
}

# record_dagger NAME CKPT EPISODES SEED: CKPT's rollouts under ecot (the expert's action on 30 %
# of the steps, 20 s a stage), every state relabelled by the expert with --step-hand-labels.
record_dagger() {
  record "$1" --episodes "$3" --seed "$4" --policy "$2" --policy-mode ecot --expert-prob 0.3 \
    --stage-s 20 --step-hand-labels "${@:5}"
}
# record_hand_sets SUFFIX [ARGS...]: record-hand's three training sets (descent-b25SUFFIX,
# downfirst-a15SUFFIX, downfirst-a35SUFFIX) with --step-hand-labels and ARGS.
record_hand_sets() {
  local x=$1; shift
  record "descent-b25$x" --episodes 25 --seed 70000 --noise 1.0 --noise-kind descent-wide \
    --step-hand-labels "$@"
  record "downfirst-a15$x" --episodes 15 --seed 80000 --down-first --step-hand-labels "$@"
  record "downfirst-a35$x" --episodes 35 --seed 80015 --down-first --step-hand-labels "$@"
}
MIXH="$D/descent-b25s*2,$D/downfirst-a15s*2,$D/downfirst-a35s*2"  # the finetune-* stages' base
# record-grasp's: record-hand's training sets with the expert closing 1.5 cm off (its tests kept)
GRASP_XY_M=${GRASP_XY_M:-0.015}
TRAING="$D/descent-b25g,$D/downfirst-a15g,$D/downfirst-a35g"
MIXG="$D/descent-b25g*2,$D/downfirst-a15g*2,$D/downfirst-a35g*2"

for stage in $STAGES; do
  case $stage in
    record)
      record descentw-test --episodes 3 --seed 90000 --noise 1.0 --noise-kind descent-wide
      record downfirst-test --episodes 3 --seed 91000 --down-first
      record descent-b25 --episodes 25 --seed 70000 --noise 1.0 --noise-kind descent-wide
      record downfirst-a15 --episodes 15 --seed 80000 --down-first
      record descent-b75 --episodes 75 --seed 70025 --noise 1.0 --noise-kind descent-wide
      record downfirst-a35 --episodes 35 --seed 80015 --down-first
      ;;
    record-hover)  # record's sets (but descent-b75) with the hover-height labels
      record descentw-testh --episodes 3 --seed 90000 --noise 1.0 --noise-kind descent-wide \
        --hover-labels
      record downfirst-testh --episodes 3 --seed 91000 --down-first --hover-labels
      record descent-b25h --episodes 25 --seed 70000 --noise 1.0 --noise-kind descent-wide \
        --hover-labels
      record downfirst-a15h --episodes 15 --seed 80000 --down-first --hover-labels
      record downfirst-a35h --episodes 35 --seed 80015 --down-first --hover-labels
      ;;
    tower)  # the conv tower and its layout heads, from the shipped checkpoint (vis-c / vis-e)
      train vis --data "$TRAIN" --steps "$TOWER_STEPS" --batch-size 64 --warmup 100 --lr 1e-3 \
        --vision-stem conv --init-from "$(twin_v1)" --box-weight 0.5 \
        --state-weight 1.0 --point-weight 1.0 --shift-px 8 --shift-labels --proprio --vision-only
      ;;
    decoder)  # the decoder on the frozen tower (dec-z's flags); the export keeps the tower's heads
      train dec --data "$D/descent-b25,$D/descent-b75,$D/downfirst-a15*2,$D/downfirst-a35*2" \
        --steps "$DECODER_STEPS" --init-from "$D/vis/export" --vision-stem conv --freeze-vision \
        --image-pos --order gripper-first --gripper-points 1 --shift-px 5 --shift-labels \
        --proprio --lr 3e-4 --warmup 30 --side-weight 5 --relation-weight 5 --side-flip 0.5 \
        --side-flip-full
      ;;
    relation)
      say "relation head into $CKPT"
      python -m agent.training.relation --data "$TRAIN" --checkpoint "$CKPT" --test "$TESTS" \
        --no-progress >>"$LOG" 2>&1
      ;;
    stage)
      say "stage head into $CKPT"
      python -m agent.training.stage --data "$TRAIN" --checkpoint "$CKPT" --test "$TESTS" \
        --no-progress >"$D/stage-fit.json" 2>>"$LOG"
      ;;
    finetune)  # twin-v2's decoder on the hover-height labels (its tower frozen), then the heads
      train dec3 --data "$D/descent-b25h*3,$D/downfirst-a15h*2,$D/downfirst-a35h*2" --steps 500 \
        --init-from "$(twin_v2)" --vision-stem conv --freeze-vision --image-pos \
        --order gripper-first --gripper-points 1 --shift-px 5 --shift-labels --proprio --lr 3e-4 \
        --warmup 30 --side-weight 5 --relation-weight 5 --side-flip 0.5 --side-flip-full
      say "relation and stage heads into $D/dec3/export"
      python -m agent.training.relation --data "$TRAIN3" --checkpoint "$D/dec3/export" \
        --test "$TESTS3" --no-progress >>"$LOG" 2>&1
      python -m agent.training.stage --data "$TRAIN3" --checkpoint "$D/dec3/export" \
        --test "$TESTS3" --no-progress >"$D/stage-fit-dec3.json" 2>>"$LOG"
      ;;
    record-hand)  # record's sets (but descent-b75) with MOVE's hand from each step's own action
      record descentw-tests --episodes 3 --seed 90000 --noise 1.0 --noise-kind descent-wide \
        --step-hand-labels
      record downfirst-tests --episodes 3 --seed 91000 --down-first --step-hand-labels
      record_hand_sets s
      ;;
    finetune-hand)  # twin-v2's decoder on them (its tower frozen), then the heads: twin-v3
      finetune_hand dech "$(twin_v2_last)" "$MIXH"
      ;;
    record-dagger)  # twin-v3's rollouts under ecot, relabelled by the expert (DAgger)
      record_dagger dagger-v3 "$(twin_v3)" "${DAGGER_EPISODES:-8}" 60000
      ;;
    finetune-dagger)  # twin-v3's decoder on record-hand's sets and the rollouts, then the heads
      finetune_hand decd "$(twin_v3)" "$MIXH,$D/dagger-v3*4"
      ;;
    record-dagger2)  # decd's rollouts, as record-dagger's
      record_dagger dagger-decd "$D/decd/export" "${DAGGER2_EPISODES:-16}" 61000
      ;;
    finetune-dagger2)  # decd's decoder on both rounds' rollouts, then the heads
      finetune_hand decd2 "$D/decd/export" \
        "$MIXH,$D/dagger-v3*3,$D/dagger-decd*3"
      ;;
    record-grasp)  # record-hand's training sets and twin-v3's rollouts, the hand closing 1.5 cm off
      record_hand_sets g --grasp-xy-m "$GRASP_XY_M"
      record_dagger dagger-g "$(twin_v3)" "${DAGGER_EPISODES:-8}" 60000 --grasp-xy-m "$GRASP_XY_M"
      ;;
    finetune-grasp)  # twin-v3's decoder on them, then the heads (on the rollouts too)
      finetune_hand decg "$(twin_v3)" "$MIXG,$D/dagger-g*4" "$TRAING,$D/dagger-g"
      ;;
    check)  # the layout heads alone, then free-running with the relation (and stage) heads
      say "check $CKPT"
      python -m agent.training.metrics --checkpoint "$CKPT" --data "$D/descentw-test" \
        --episodes 0:12 --max-steps 96 --heads >"$D/check-heads.json" 2>>"$LOG"
      python -m agent.training.metrics --checkpoint "$CKPT" --data "$D/descentw-test" \
        --episodes 0:12 --max-steps 96 --free --heads --relation >"$D/check-free.json" 2>>"$LOG"
      if grep -q '"stage"' "$CKPT/config.json"; then
        python -m agent.training.metrics --checkpoint "$CKPT" --data "$D/descentw-test" \
          --episodes 0:12 --max-steps 96 --free --heads --relation --stage \
          >"$D/check-free-stage.json" 2>>"$LOG"
      fi
      ;;
    loop)  # closed loop under ecot on session 17's held-out layouts, scored against the expert
      if [ ! -d "$D/$LOOP_OUT" ]; then
        rm -rf "$D/$LOOP_OUT.partial"
        say "closed loop: $LOOP_EPISODES episodes a suite"
        python -m sim_twin.record --suite all --episodes "$LOOP_EPISODES" --seed 30000 \
          --out "$D/$LOOP_OUT.partial" --policy "$LOOP_CKPT" --policy-mode ecot --expert-prob 0 \
          --workers "$WORKERS" --no-turn --no-progress >>"$LOG" 2>&1
        mv "$D/$LOOP_OUT.partial" "$D/$LOOP_OUT"
      fi
      python -m sim_twin.agreement "$D/$LOOP_OUT" >"$D/$LOOP_OUT-agreement.txt" 2>>"$LOG"
      say "closed loop scored: $D/$LOOP_OUT-agreement.txt"
      ;;
  esac
done
say "done: $STAGES"
