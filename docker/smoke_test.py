"""Build-time check of the GPU image: the FLA kernels import and ``LADY_KERNELS=fla`` selects them.

``LADY_KERNELS=auto`` falls back to the PyTorch ops on any import error, silently, so an image whose
FLA install is broken would still run, slowly; this fails the build instead. No GPU is needed.

    LADY_KERNELS=fla python docker/smoke_test.py
"""

import importlib
import os

from lady.mixers.ops import kernel_mode, kernel_path

FAMILIES = {
    "fla.ops.gla": "chunk_gla",
    "fla.ops.simple_gla": "chunk_simple_gla",
    "fla.ops.delta_rule": "chunk_delta_rule",
    "fla.ops.rwkv7": "chunk_rwkv7",
}

for module, name in FAMILIES.items():
    getattr(importlib.import_module(module), name)  # raises with FLA's own error if it cannot load
assert kernel_mode() == "fla", f"run with LADY_KERNELS=fla (got {os.environ.get('LADY_KERNELS')!r})"
assert kernel_path("cuda") == "fla", "LADY_KERNELS=fla does not select the FLA kernels for CUDA tensors"
print("FLA kernels import and are selected:", ", ".join(f"{m}.{n}" for m, n in FAMILIES.items()))
