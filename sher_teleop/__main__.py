import sys

from sher_teleop.cli import main

sys.exit(main())
