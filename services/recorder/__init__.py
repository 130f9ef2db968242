"""The topside recorder: subscribes to every seaservo topic and logs it to Rerun.

It is a service (a process with its own liveliness token and Health, started by the
launcher like the four product services), so it lives in ``services/``; it runs topside,
so the vehicle-side services never import Rerun nor pay for logging in their loops.
``telemetry.py`` owns the entity layout, shared with the one-process ``seaservo sim``.
"""
