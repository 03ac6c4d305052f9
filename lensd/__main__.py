import sys

from lensd.cli import main

sys.exit(main())
