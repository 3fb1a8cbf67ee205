import sys

from mjx_shm.cli import main

sys.exit(main())
