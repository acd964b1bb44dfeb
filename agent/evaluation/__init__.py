"""Closed-loop evaluation of ECoT modes in the twin, through the full agent; the Fast ECoT
paper's tables for the twin.

    python -m agent.evaluation --suites all --modes ecot,fast,fast-async --episodes 3 --report DIR

`plan.py` turns suites x modes into jobs (one `run_agent` per mode and task, its own ports);
`jobs.py` runs them as subprocesses (`job.py`), several at once where cores allow;
`faithfulness.py` measures action faithfulness AF_i in process on recorded frames;
`ablation.py` names the rows of the paper's Table 4 (their schedulers are registered modes);
`report.py` aggregates, writes Markdown + PNG plots and the --json summary.
"""
