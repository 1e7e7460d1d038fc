"""The offline half of ler-precoder: build every LER's basis and write it to the store.

Run it as ``python -m precompute --config FILE [--store URL] [--ler ID ...]
[--force] [--jobs N]`` (:mod:`precompute.cli`); the work itself is
:func:`precoder.build.run`. ``python -m precompute worker`` runs a build
worker and ``--distributed`` hands the builds to such workers
(:mod:`precompute.distributed`).
"""
