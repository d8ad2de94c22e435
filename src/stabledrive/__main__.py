import sys

from stabledrive.cli import main

sys.exit(main())
