"""Studies (layer 7): a TOML configuration (:mod:`.config`) run as resumable tasks over MPI ranks
(:mod:`.runner`), the scaling-law fits (:mod:`.fits`), the paper's figures (:mod:`.figures`),
the Markdown report (:mod:`.report`), the extended-XYZ export of packings and modes
(:mod:`.export`) and the default scene of ``./run`` (:mod:`.scene`).
"""
from .config import (FitsConfig, QuarticConfig, Series, SpectraConfig, StudyConfig, StudyError,
                     Task, Variant, config_digest, expand_tasks, load_config, parse_config)
from .runner import Results, pool_studies, read_studies, read_study, run_study, run_task

__all__ = ["FitsConfig", "QuarticConfig", "Series", "SpectraConfig", "StudyConfig", "StudyError",
           "Task", "Variant", "config_digest", "expand_tasks", "load_config", "parse_config",
           "Results", "pool_studies", "read_studies", "read_study", "run_study", "run_task"]
