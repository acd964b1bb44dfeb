"""The reasoning worker: ECoT runtime, models, engines and the Fast ECoT schedulers.

Light to import: `ecot` and `actions` need only numpy; torch, transformers and vllm are imported
lazily inside `models`, `engines` and `schedulers`, so the robot side never pulls them in.
See docs/reasoner.md.
"""
