import sys

from mavform.cmd_sitl import main

sys.exit(main())
