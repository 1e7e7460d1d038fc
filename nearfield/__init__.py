"""Near-field maths of ler-precoder: pure functions on numpy arrays, no I/O.

Every length in this package is in wavelengths (suffix ``_wl``); conversion from
metres happens once, at the edge, through :mod:`nearfield.units`.
"""
