"""``python -m topnet_ros``: the ``topnet`` command (also what ``torchrun -m topnet_ros`` runs)."""

import sys

from topnet_ros.commands.cli import main

sys.exit(main())
