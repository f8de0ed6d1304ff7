"""Hand model timings: procedural build, forward/backward, side by side with smplx.

    .venv/bin/python bench/bench_hands.py

Prints medians over repeated runs; the smplx column is measured in the same
process on the same exported model.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from timing import median_seconds


def main() -> None:
    from dytact_core.hands import export_mano_pickle, load_hand_model, procedural

    # One thread: on a shared 2-core machine, thread contention dominates otherwise.
    torch.set_num_threads(1)

    build = median_seconds(lambda: procedural._right_hand.__wrapped__(), 3)
    print(f"procedural build (uncached, right hand): median {build * 1e3:.0f} ms over 3")

    model = load_hand_model()
    print(f"procedural hand: V={model.num_vertices} F={int(model.faces.shape[0])}")
    try:
        import smplx
    except ImportError:
        smplx = None
    with tempfile.TemporaryDirectory() as tmp:
        export_mano_pickle(model, Path(tmp) / "MANO_RIGHT.pkl")
        ref = smplx.MANO(model_path=tmp, is_rhand=True, use_pca=False, flat_hand_mean=True) if smplx else None
        print(f"{'batch':>6} {'ours fwd ms':>12} {'smplx fwd ms':>13} {'ratio':>6} {'ours fwd+bwd ms':>16}")
        for batch in (1, 16, 128):
            orient = torch.randn(batch, 3) * 0.5
            pose = (torch.randn(batch, 45) * 0.5).requires_grad_()
            betas = torch.randn(batch, 10)
            transl = torch.zeros(batch, 3)
            with torch.no_grad():
                ours = median_seconds(lambda: model(orient, pose, betas, transl), 50)
                theirs = (
                    median_seconds(lambda: ref(global_orient=orient, hand_pose=pose, betas=betas, transl=transl), 50)
                    if ref
                    else float("nan")
                )

            def step():
                model(orient, pose, betas, transl).vertices.sum().backward()

            both = median_seconds(step, 20)
            print(f"{batch:>6} {ours * 1e3:>12.2f} {theirs * 1e3:>13.2f} {theirs / ours:>6.2f} {both * 1e3:>16.2f}")


if __name__ == "__main__":
    main()
