"""A tiny synthetic V2X set shared by the train / eval tests (made once per test session)."""

from pathlib import Path


def tiny_synth(tmp_path_factory) -> Path:
    """2 short scenes (one train, one test), 16-beam LiDARs: 6 train and 6 test samples with the
    demo config. Cached under the session's base temp folder."""
    root = tmp_path_factory.getbasetemp() / "tiny_synth"
    done = root / ".done"
    if not done.exists():
        from dataclasses import replace

        from riskmm.data.synth import SynthConfig, generate_dataset

        cfg = SynthConfig(duration_s=6.0, warmup_s=2.0, split=(0.5, 0.0, 0.5))
        cfg = replace(
            cfg,
            cav_lidar=replace(cfg.cav_lidar, beams=16, azimuths=512),
            infra_lidar=replace(cfg.infra_lidar, beams=16, azimuths=512),
        )
        generate_dataset(root, 2, 0, config=cfg, progress=False, overwrite=True)
        done.write_text("ok")
    return root
