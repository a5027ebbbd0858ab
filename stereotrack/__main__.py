import sys

from stereotrack.cli import main

sys.exit(main())
