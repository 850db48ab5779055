"""oetdm: autonomous optoelectronic-tweezer microrobots.

The rooms install as subpackages: ``oetdm.pipeline`` (pure computation), ``oetdm.devices``
(the hardware boundary and its simulated twins), ``oetdm.sim`` (the simulated world) and
``oetdm.daemon`` (the service and the ``oetdm`` command line).
"""
