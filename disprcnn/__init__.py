"""The application on top: the ``disprcnn`` command line, benchmarks and artifact inspection (the only layer that imports ``stages``)."""
