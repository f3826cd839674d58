import sys

from mavform.cli.sitl import main

sys.exit(main())
