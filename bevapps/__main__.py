import sys

from bevapps.cli import main

sys.exit(main())
