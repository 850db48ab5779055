"""``python -m oetdm.daemon`` is the ``oetdm`` command (as is ``python -m oetdm``)."""

import sys

from oetdm.daemon.cli import main

sys.exit(main())
