"""Teleoperate the degraded arm with mouse and keyboard and record teleop episodes (the paper's interface).

    python recipes/teleop.py --task 0 --joint 3 --weakness 0.5 --root data/teleop
    python recipes/teleop.py --task 2 --init-state 10 --health 1,0.7,1,1,1,1,1 --root data/teleop

The key map is printed on start and shown in the window; ``hvla.agents.teleop`` documents the mapping.
Needs a display and the ``teleop`` extra (``pip install -e ".[teleop]"``).
"""

import datasets

from hvla.agents.teleop import main

if __name__ == "__main__":
    datasets.disable_progress_bars()
    main()
