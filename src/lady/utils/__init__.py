"""Training utilities: instantiators, rank-zero logging, config helpers."""

from lady.utils.config import check_config, metric_value, register_resolvers, write_json_atomic
from lady.utils.instantiators import instantiate_callbacks, instantiate_loggers
from lady.utils.pylogger import RankedLogger, process_rank

__all__ = [
    "RankedLogger",
    "check_config",
    "instantiate_callbacks",
    "instantiate_loggers",
    "metric_value",
    "process_rank",
    "register_resolvers",
    "write_json_atomic",
]
