"""The ``multipoint`` command line (:mod:`~multipoint.cli.main`), its exit codes (:mod:`~multipoint.cli.exits`)
and the API reference builder (:mod:`~multipoint.cli.apidoc`).

Imports: every layer; nothing in the package imports the command line.
"""
