"""difik's bundled URDFs (installed as the ``difik.robots`` package data)."""
