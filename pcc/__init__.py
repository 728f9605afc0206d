"""The ``pcc`` command line: ``pcc <command> --help`` (or ``python -m pcc``).

The library packages (``pcc_envs``, ``safety_filter``, ``agents``, ``train``) have no CLI; this
package only parses arguments and calls them, the paper experiments (:mod:`experiments`) and
the benchmarks (:mod:`benchmarks`).
"""
