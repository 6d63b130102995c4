import sys

from sim_bridge.node import main

sys.exit(main())
