"""Policy models behind one interface (`PolicyModel`): the twin, OpenVLA/ECoT HF checkpoints.
Importing this package imports torch; keep it out of the robot side."""
