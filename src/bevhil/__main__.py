import sys

from bevhil.cli import main

sys.exit(main())
