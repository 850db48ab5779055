"""``python -m oetdm`` is the ``oetdm`` command."""

import sys

from oetdm.daemon.cli import main

sys.exit(main())
