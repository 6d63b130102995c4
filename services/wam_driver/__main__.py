import sys

from services.wam_driver.node import main

sys.exit(main())
