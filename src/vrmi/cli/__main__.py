import sys

from vrmi.cli import main

sys.exit(main())
