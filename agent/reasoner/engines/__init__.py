"""Engines: one interface (`base.Engine`), transformers and vLLM implementations.

    ENGINES = {"transformers": ..., "transformers-cb": ..., "transformers-static": ...,
               "vllm": ..., "vllm-offline": ...}

"transformers" is continuous batching over the model's own layers with a fixed KV pool
(batched.py); "transformers-cb" is transformers' `init_continuous_batching` (hf.py), kept for
comparison; "transformers-static" is left-padded `generate` batches (the paper's contrast).
`make_engine(name, policy, **opts)` builds one; the heavy modules are imported on demand.
"""

from __future__ import annotations

from importlib import import_module

# name -> (module, class): explicit, imported only when that engine is built.
ENGINES: dict[str, tuple[str, str]] = {
    "transformers": ("agent.reasoner.engines.batched", "BatchedEngine"),
    "transformers-cb": ("agent.reasoner.engines.hf", "ContinuousEngine"),
    "transformers-static": ("agent.reasoner.engines.hf", "StaticEngine"),
    "vllm": ("agent.reasoner.engines.vllm_engine", "VllmEngine"),
    "vllm-offline": ("agent.reasoner.engines.vllm_engine", "VllmOfflineEngine"),
}


def make_engine(name: str, policy, **opts):
    if name not in ENGINES:
        raise ValueError(f"unknown engine {name!r}; choose one of {sorted(ENGINES)}")
    module, cls = ENGINES[name]
    return getattr(import_module(module), cls)(policy, **opts)
