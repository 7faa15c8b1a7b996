"""The ``oodd-logs`` command line: thin click commands over the library."""
