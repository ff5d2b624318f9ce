"""The session archive's implementation, below its public front :mod:`labrig.session` (which creates, opens and
salvages sessions and re-exports what callers need).

Modules, in import order (no cycle; ``tests/session/test_archive_imports.py`` checks it):
:mod:`~labrig.archive.records` (records, checksums, the ``Store`` protocol), :mod:`~labrig.archive.checks`
(input checks), :mod:`~labrig.archive.h5meta` (HDF5 metadata conventions), :mod:`~labrig.archive.h5layout`
(SESSION.h5's layout), :mod:`~labrig.archive.wal` (the side folder's journal and parts),
:mod:`~labrig.archive.salvage` (recovery from the parts' own records), the stores
:mod:`~labrig.archive.store_hdf5` and :mod:`~labrig.archive.store_memory`, and :mod:`~labrig.archive.core`
(:class:`Session`, :class:`Capture`). The format is described in docs/design.md, "The session archive"."""
