"""The tracker: ``Tracker`` (``tracker.py``) composing the rigid stage (``rigid.py``), the status
machine (``status.py``), the temporal pose filter and the expression stage (``expression.py``),
configured by ``TrackConfig`` (``config.py``). Import from the modules: this package imports
nothing, so reading a config does not load the registration code."""
