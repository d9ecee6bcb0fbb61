"""The alignment's pose studies and the shared-session check (split from test_align.py so that the
two test processes share the alignment work; the fixtures and helpers live there)."""

from __future__ import annotations

import numpy as np
import pytest
from test_align import (  # noqa: F401 (fixtures used by name)
    POSES_IN_TESTS,
    A,
    _pose_study,
    _run_study,
    james,
    mp_session,
    needs_bpy,
    needs_dlib,
    needs_mediapipe,
    reference,
    template,
)

from realy_build.core.obj import read_obj
from realy_build.core.transforms import random_pose


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_james_from_random_poses_textured(menpo_dir, james, template, reference, tmp_path, mp_session):
    _run_study("textured", menpo_dir, james, template, reference, tmp_path, mp_session)


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_james_from_random_poses_shaded(menpo_dir, james, template, reference, tmp_path, mp_session):
    """The texture removed: the detector sees the shaded geometry only (reported, same limits)."""
    _run_study("shaded", menpo_dir, james, template, reference, tmp_path, mp_session)


@needs_bpy
@needs_dlib
@pytest.mark.slow
def test_james_from_random_poses_with_dlib(menpo_dir, james, template, reference, tmp_path):
    _run_study("dlib", menpo_dir, james, template, reference, tmp_path)  # (its own session: another detector)


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_a_shared_session_gives_the_transforms_of_fresh_scenes(menpo_dir, james, template, tmp_path):
    """Two posed copies of james aligned in one AlignSession (one detector; the second scan swapped
    into the first one's Blender scene, its texture removed: shaded, started from landmarks) give
    the transforms, iterations and renders of a fresh scene and detector per scan. Measured: the
    same transforms bit for bit (differences 0.0); the tolerances below are 1e-9 (relative)."""
    from realy_build.rendering.scene import PreviewScene

    _, gt = james
    rng = np.random.default_rng(32)
    T_a, T_b = random_pose(rng), random_pose(rng)
    a = A.write_posed_copy(menpo_dir / "james.obj", T_a, tmp_path / "a" / "james.obj")
    b = A.write_posed_copy(menpo_dir / "james.obj", T_b, tmp_path / "b" / "james.obj")
    textured, shaded = A.AlignSettings(), A.AlignSettings(shaded=True)
    jobs = [(a, textured, None), (b, shaded, T_b.apply(gt))]
    with A.AlignSession(textured) as session:
        A.template_targets(template, session.detector, textured)  # the calibration, once (cached) for all runs
        fresh = [A.align_scan(read_obj(p), p, template, s, init, subject=p.parent.name) for p, s, init in jobs]
        shared = [session.align(read_obj(p), p, template, init, subject=p.parent.name, settings=s)
                  for p, s, init in jobs]
        assert (session.scenes_built, session.meshes_swapped) == (1, 1)
        with pytest.raises(ValueError, match="session's detector is mediapipe"):
            session.align(read_obj(a), a, template, settings=A.AlignSettings(detector="dlib"))
        # anything that resets Blender (here another scene) is noticed: the next scan gets a new scene
        PreviewScene(read_obj(a), a, A._render_cfg(textured, 64)).close()
        session.scene_for(read_obj(b), b, shaded, "b")
        assert (session.scenes_built, session.meshes_swapped) == (2, 1)
    for f, s, (p, _, _) in zip(fresh, shared, jobs):
        F, S = f.transform, s.transform
        diffs = (abs(S.scale / F.scale - 1), float(np.abs(S.R - F.R).max()),
                 float(np.abs(S.t - F.t).max() / np.abs(F.t).max()))
        print(f"shared vs fresh scene, {p.parent.name}: scale {diffs[0]:.2e}, R {diffs[1]:.2e}, t {diffs[2]:.2e} "
              f"(relative); {len(s.iterations)} iterations, {s.renders} renders, {s.seconds:.1f} s vs "
              f"{f.seconds:.1f} s")
        assert len(s.iterations) == len(f.iterations) and s.renders == f.renders and s.start == f.start
        assert max(diffs) <= 1e-9
        np.testing.assert_allclose(s.detection.points, f.detection.points, rtol=0, atol=1e-6)
