"""Teleoperate the degraded arm with mouse and keyboard and record teleop episodes (the paper's interface).

    python recipes/teleop.py --task 0 --joint 3 --weakness 0.5 --root data/teleop
    python recipes/teleop.py --task 2 --init_state 10 --health "[1, 0.7, 1, 1, 1, 1, 1]" --root data/teleop

The key map is printed on start and shown in the window; ``hvla.agents.teleop`` documents the mapping.
Needs a display (a desktop, ``ssh -X``, or ``xvfb-run`` on a headless machine; docs/data.md) and the
``teleop`` extra (``pip install -e ".[teleop]"``).
"""

import datasets

from hvla.agents.teleop import NoDisplayError, run_teleop
from hvla.configs import parse_config
from hvla.configs.teleop import TeleopRecipeConfig


def main(config: TeleopRecipeConfig) -> None:
    try:
        run_teleop(config.session())
    except NoDisplayError as error:
        raise SystemExit(f"error: {error}") from None
    except KeyboardInterrupt:
        print(f"interrupted: any unsaved episode is discarded; the dataset at {config.root} is finalized")


if __name__ == "__main__":
    datasets.disable_progress_bars()
    main(parse_config(TeleopRecipeConfig))
