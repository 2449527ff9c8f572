"""Built-in configurations, installed as package data of ``spray_hil.configs``.

Robot configs (``asr``, ``paper``), fault scripts (``faults/``) and Zenoh configs
(``zenoh/``) are read through :mod:`spray_hil.resources`, so they are found the same
way from a checkout and from an installed wheel.
"""
