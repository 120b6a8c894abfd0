import sys

from dhc_ros.training.imitation.cli import main

sys.exit(main())
