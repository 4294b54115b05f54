"""Worker processes of qpa's host backend (``env.backend = "host"``): MetaWorld v3 and Gymnasium environments
stepped for the Rust trainer through a shared-memory file. ``worker.py`` runs as a script under the
interpreter ``env.python`` names, so it imports nothing from this repository but ``host_env.testing``."""
