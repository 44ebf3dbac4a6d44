"""Command line: ``python -m pipeline [key=value ...]`` (Hydra).

Kept free of side effects at import time beyond registering the schema:
dask worker processes re-import ``__main__``.
"""
import sys

import hydra
from omegaconf import DictConfig
from omegaconf.errors import MissingMandatoryValue

from pipeline.config import ConfigError, register

register()


@hydra.main(config_path="../conf", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    from pipeline.run import run

    try:
        run(cfg)
    except (ConfigError, FileNotFoundError, MissingMandatoryValue) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted: finished work is kept; rerun the same command to go on", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
