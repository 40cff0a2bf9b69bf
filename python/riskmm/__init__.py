"""riskmm: cooperative (V2X) end-to-end driving with a risk map as middleware and a learned,
differentiable MPC planner (RiskMM, RA-L 2025), with the hot paths in Rust.

The house (DESIGN §1), bottom up: ``riskmm.errors``, ``checks``, ``grid``, ``frames``, ``config``,
``batch`` (shared types: import no data code and not the extension); ``riskmm.ops`` (the Rust ops
as torch functions); ``riskmm.data`` (reader, synthetic scenes, samples, collate);
``riskmm.models``; ``riskmm.metrics``; ``riskmm.engine`` (train loop, checkpoints, distributed, run
log, evaluation); ``riskmm.report`` (figures and report text); ``riskmm.cli`` (the ``riskmm``
command).

``riskmm.__version__`` is the compiled extension's version, loaded when first asked for, so that
``import riskmm.config`` does not load the extension.
"""


def __getattr__(name: str):
    if name == "__version__":
        from riskmm._core import __version__

        return __version__
    raise AttributeError(f"module 'riskmm' has no attribute {name!r}")


__all__ = ["__version__"]
