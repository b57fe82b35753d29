"""The ``lpguide`` command: parses arguments, calls one entry point of :mod:`lpguide`, :mod:`sim`
or :mod:`experiments`, prints the result. Nothing imports it."""
