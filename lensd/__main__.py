import sys

from lensd.cli.main import main

sys.exit(main())
