"""Training utilities: instantiators, rank-zero logging, config helpers.

Names are imported on first use (PEP 562), so that a command importing one helper does not pay for
the others' dependencies.
"""

from __future__ import annotations

from lady.utils.lazy import lazy_exports

_EXPORTS = {
    "check_config": "lady.utils.config",
    "metric_value": "lady.utils.config",
    "register_resolvers": "lady.utils.config",
    "instantiate_callbacks": "lady.utils.instantiators",
    "instantiate_loggers": "lady.utils.instantiators",
    "RankedLogger": "lady.utils.pylogger",
    "process_rank": "lady.utils.pylogger",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports(__name__, _EXPORTS)
