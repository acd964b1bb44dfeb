"""The MuJoCo twin of the cell: a Panda on a table, tasks, a franka-node-compatible arm server,
a rendered camera and a scripted expert.

Run it as `python -m sim_twin.serve --config FILE`; the expert policy as
`python -m sim_twin.expert_worker --config FILE`. Nothing in `agent` imports this package.
"""
