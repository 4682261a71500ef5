"""The optimiser inside other tools: the CAMPA generator standard (:mod:`~multipoint.interop.generator`), an Xopt
generator (:mod:`~multipoint.interop.xopt`, also importable as ``multipoint.xopt``) and Badger environments and
routines (:mod:`~multipoint.interop.badger`).

Each module here needs an optional extra (named in its docstring) and is imported only by its user.

Imports: :mod:`multipoint.common`, :mod:`multipoint.record`, :mod:`multipoint.contract`,
:mod:`multipoint.optimiser`.
"""
