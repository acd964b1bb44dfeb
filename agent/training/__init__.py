"""Training the twin ECoT policy on recorded twin demonstrations, on a CPU.

    python -m agent.training --data /work/data/twin-demos --out /work/data/train-run [--steps N]
                             [--resume] [--seed S]

`data.py` turns episodes into ECoT training sequences, `loop.py` runs the optimisation with
atomic checkpoints and exact resume, `report.py` writes the JSONL log's loss curve.
"""
