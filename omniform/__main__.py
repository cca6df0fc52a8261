import sys

from omniform.cli import main

sys.exit(main())
