"""The durable run record: its format, defined once (:mod:`~multipoint.record.record_format`), and the directory
that writes and reads it (:mod:`~multipoint.record.store`).

Imports: nothing of ``multipoint`` (the record holds plain data; the layers above turn it back into objects).
"""
