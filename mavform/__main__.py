import sys

from mavform.cli import main

sys.exit(main())
