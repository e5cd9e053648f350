import sys

from oscarm.cli import main

sys.exit(main())
