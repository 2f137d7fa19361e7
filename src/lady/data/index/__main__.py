import sys

from lady.data.index.cli import main

sys.exit(main())
