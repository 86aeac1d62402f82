"""The OrbitGrasp inference service (FastAPI): :func:`create_app` builds it, ``orbitgrasp serve`` runs it."""
