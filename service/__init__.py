"""The real-time HTTP service: FastAPI app, settings, basis cache, solver dispatch.

Run it with ``python -m service --config FILE [--store URL] [--workers N]``
(see :mod:`service.__main__`); build an app in code with
:func:`service.app.create_app`. This package's ``__init__`` imports nothing
heavy, so that the heavy-solver worker processes (:mod:`service.heavy`) start
without FastAPI.
"""
