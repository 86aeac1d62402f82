"""OrbitGrasp: SE(3)-equivariant grasp detection.

The distribution installs three packages under this namespace, each living in
its own top-level folder of the repository:

- :mod:`orbitgrasp.model` (``model/``): geometry, network, detection pipeline.
- :mod:`orbitgrasp.service` (``service/``): the HTTP/gRPC inference service.
- :mod:`orbitgrasp.simulator` (``simulator/``): the PyBullet harness and benchmark.

The console script ``orbitgrasp`` is :func:`orbitgrasp.cli.main`.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
