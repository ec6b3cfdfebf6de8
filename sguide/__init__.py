"""sguide: robot navigation policies trained with stochastic guidance (Xie et al.).

One import namespace over the repository's folders (pyproject's ``package-dir``):
``sguide.common`` is ``common/`` (the lower layer), ``sguide.services`` is ``services/``
(the roles), ``sguide.deploy`` is ``deploy/`` (package data), and this folder holds what
sits above both: the command line (``sguide.cli``) and the benchmarks (``sguide.bench``).
"""

__version__ = "0.1.0"
