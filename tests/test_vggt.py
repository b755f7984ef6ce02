"""VGGT re-implementation vs the reference vectors in ../shared/vggt_reference.

Criterion (README §2): ``max|mine - ref| <= 1e-5 * max|ref|`` for every stored float
tensor; preprocessing must match exactly.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

# COLMAP_VGGTGS_VGGT_REFERENCE: another copy of the folder (the GPU machine gets only what a call carries)
REF = Path(os.environ.get("COLMAP_VGGTGS_VGGT_REFERENCE")
           or Path(__file__).resolve().parents[1].parent / "shared" / "vggt_reference")
pytestmark = pytest.mark.skipif(not REF.is_dir(), reason=f"VGGT reference vectors not found at {REF}")

from colmap_vggtgs.errors import WeightsError  # noqa: E402
from colmap_vggtgs.frontend.vggt import (  # noqa: E402
    ENV_VAR,
    VGGT,
    VGGTConfig,
    depth_to_world_points,
    extri_intri_to_pose_encoding,
    load_and_preprocess_images,
    load_and_preprocess_images_square,
    load_images,
    load_vggt,
    pose_encoding_to_extri_intri,
    rescale_intrinsics,
    resample_maps_to_working,
    resolve_weights,
)
from colmap_vggtgs.frontend.vggt.weights import check_state_dict, read_state_dict  # noqa: E402

TOL = 1e-5
CASES = ["a", "b", "c", "d", "e"]


def _load(name: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(REF / name))


def rel_err(mine: torch.Tensor, ref: torch.Tensor) -> float:
    mine, ref = mine.detach().double(), ref.double()
    assert mine.shape == ref.shape, (mine.shape, ref.shape)
    scale = ref.abs().max().item()
    diff = (mine - ref).abs().max().item()
    return diff / scale if scale > 0 else diff


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The tiny model is far too small to gain from intra-op threads; one thread avoids
    OpenMP spin contention on a busy 2-core CI machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def tiny_weights() -> dict[str, torch.Tensor]:
    return _load("tiny_weights.safetensors")


@pytest.fixture(scope="module")
def tiny_model(tiny_weights) -> VGGT:
    model = VGGT(VGGTConfig.tiny(enable_point=True))
    model.load_state_dict(tiny_weights, strict=True)
    return model.eval()


def _tsv(name: str) -> list[tuple[str, tuple[int, ...]]]:
    rows = []
    for line in (REF / name).read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        key, shape, _dtype = line.split("\t")
        rows.append((key, tuple(int(x) for x in shape.strip("[]").split(",") if x.strip())))
    return rows


def _run(model: VGGT, images: torch.Tensor, **kw) -> tuple[dict, dict]:
    debug: dict[str, torch.Tensor] = {}
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH):
        out = model(images, return_tokens=True, debug=debug, **kw)
    return out, debug


def _collect(out: dict, debug: dict, hw: tuple[int, int]) -> dict[str, torch.Tensor]:
    mine = dict(debug)
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        if k in out:
            mine[k] = out[k]
    for i, p in enumerate(out.get("pose_enc_list", [])):
        mine[f"pose_enc_list.{i}"] = p
    for i, t in enumerate(out["aggregated_tokens"]):
        if t is not None:
            mine[f"aggregated_tokens.{i}"] = t
    if "pose_enc" in out:
        mine["extrinsic"], mine["intrinsic"] = pose_encoding_to_extri_intri(out["pose_enc"], hw)
        if out["pose_enc"].shape[0] == 1:
            mine["unprojected_world_points"] = depth_to_world_points(
                out["depth"][0].double(), mine["extrinsic"][0].double(), mine["intrinsic"][0].double()
            )
    return mine


# ----------------------------------------------------------------------------------------
# architecture / state-dict layout
# ----------------------------------------------------------------------------------------


def test_1b_state_dict_keys_and_shapes_on_meta():
    ref = _tsv("vggt_1b_state_dict.tsv")
    assert len(ref) == 1797
    with torch.device("meta"):
        model = VGGT(VGGTConfig(enable_point=True))
    mine = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    # every non-track key, in order, with its shape
    assert mine == ref[: len(mine)]
    rest = ref[len(mine) :]
    assert rest and all(k.startswith("track_head.") for k, _ in rest)
    assert len(rest) == 394
    assert not any(k.startswith("track_head.") for k, _ in mine)
    n_params = sum(math.prod(s) for _, s in mine)
    assert n_params == 1256537516 - 65941396
    assert not list(model.buffers())


def test_tiny_state_dict_layout_and_config_json():
    cfg = VGGTConfig.from_reference_json(REF / "tiny_config.json")
    assert cfg == VGGTConfig.tiny(enable_point=True)
    with torch.device("meta"):
        model = VGGT(cfg)
    mine = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert mine == _tsv("tiny_state_dict.tsv")


def test_track_head_not_implemented():
    with pytest.raises(NotImplementedError):
        with torch.device("meta"):
            VGGT(VGGTConfig(enable_track=True))


def test_needed_layers():
    assert VGGTConfig().needed_layers() == (4, 11, 17, 23)
    assert VGGTConfig(enable_depth=False).needed_layers() == (23,)
    assert VGGTConfig.tiny().needed_layers() == (0, 1, 2, 3)


# ----------------------------------------------------------------------------------------
# numerical reproduction of the reference vectors
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES)
def test_reference_vectors(case, tiny_model):
    vec = _load(f"tiny_vectors_{case}.safetensors")
    images = vec["images"]
    out, debug = _run(tiny_model, images, keep_all_layers=True)
    hw = tuple(images.shape[-2:])
    mine = _collect(out, debug, hw)
    assert out["patch_start_idx"] == int(vec["patch_start_idx"])
    report = {}
    for key, ref in vec.items():
        if key in ("images", "patch_start_idx"):
            continue
        assert key in mine, f"case {case}: no output for stored key {key}"
        if not ref.is_floating_point():
            assert torch.equal(mine[key], ref), key
            continue
        report[key] = rel_err(mine[key], ref)
    worst = max(report, key=report.get)
    print(f"case {case}: worst {worst} {report[worst]:.2e}")
    bad = {k: v for k, v in report.items() if not v <= TOL}
    assert not bad, f"case {case} exceeds {TOL}: {bad}"
    # output shapes of the public dict
    B, S = out["pose_enc"].shape[:2]
    H, W = hw
    assert out["depth"].shape == (B, S, H, W, 1)
    assert out["depth_conf"].shape == (B, S, H, W)
    assert out["world_points"].shape == (B, S, H, W, 3)
    assert len(out["pose_enc_list"]) == 4


def test_inference_options_are_neutral(tiny_model):
    """Dropping unused layers and chunking the DPT heads do not change the outputs."""
    vec = _load("tiny_vectors_a.safetensors")
    full, _ = _run(tiny_model, vec["images"], keep_all_layers=True)
    lean, _ = _run(tiny_model, vec["images"], frames_chunk_size=1)
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert rel_err(lean[k], full[k]) <= TOL, k
    # the lean run keeps only the layers the heads read
    kept = [i for i, t in enumerate(lean["aggregated_tokens"]) if t is not None]
    assert kept == list(tiny_model.config.needed_layers())


def test_camera_only_model_keeps_last_layer(tiny_weights):
    model = VGGT(VGGTConfig.tiny(enable_depth=False))
    sd = check_state_dict(model, tiny_weights)
    model.load_state_dict(sd, strict=True)
    vec = _load("tiny_vectors_b.safetensors")
    out, _ = _run(model.eval(), vec["images"])
    assert [i for i, t in enumerate(out["aggregated_tokens"]) if t is not None] == [3]
    assert rel_err(out["pose_enc"], vec["pose_enc"]) <= TOL
    assert "depth" not in out


def test_case_f_fov_clip(tiny_weights):
    vec = _load("tiny_vectors_f_fovclip.safetensors")
    sd = dict(tiny_weights)
    sd["camera_head.pose_branch.fc2.bias"] = vec["override.camera_head.pose_branch.fc2.bias"]
    model = VGGT(VGGTConfig.tiny(enable_depth=False))
    model.load_state_dict(check_state_dict(model, sd), strict=True)
    out, _ = _run(model.eval(), vec["images"])
    hw = tuple(vec["images"].shape[-2:])
    mine = {"pose_enc": out["pose_enc"]}
    mine.update({f"pose_enc_list.{i}": p for i, p in enumerate(out["pose_enc_list"])})
    mine["extrinsic"], mine["intrinsic"] = pose_encoding_to_extri_intri(out["pose_enc"], hw)
    # frames 1 and 2 are clipped by the FoV ReLU: fy = +inf there, as in the reference
    ref_K = vec["intrinsic"]
    assert torch.isinf(ref_K[0, 1:, 1, 1]).all() and (ref_K[0, 1:, 1, 1] > 0).all()
    assert torch.equal(torch.isinf(mine["intrinsic"]), torch.isinf(ref_K))
    assert torch.equal(mine["intrinsic"][torch.isinf(ref_K)], ref_K[torch.isinf(ref_K)])
    for key in ["pose_enc", "extrinsic", "intrinsic"] + [f"pose_enc_list.{i}" for i in range(4)]:
        ref, m = vec[key], mine[key]
        fin = torch.isfinite(ref)
        assert torch.equal(fin, torch.isfinite(m)), key
        err = rel_err(m[fin], ref[fin])
        assert err <= TOL, (key, err)
    assert (out["pose_enc"][0, 1:, 7] == 0).all()


def test_bf16_autocast_cpu_smoke(tiny_weights):
    """bf16 aggregator (weights cast, autocast) runs and stays close; heads return fp32."""
    vec = _load("tiny_vectors_b.safetensors")
    model = VGGT(VGGTConfig.tiny())
    model.load_state_dict(check_state_dict(model, tiny_weights), strict=True)
    model.eval().cast_aggregator_(torch.bfloat16)
    assert model.aggregator_weight_dtype() == torch.bfloat16
    assert model.aggregator.frame_blocks[0].ls1.gamma.dtype == torch.float32
    with torch.no_grad():
        out = model(vec["images"])
    assert out["depth"].dtype == torch.float32 and out["pose_enc"].dtype == torch.float32
    assert rel_err(out["pose_enc"], vec["pose_enc"]) < 0.1
    assert rel_err(out["depth"], vec["depth"]) < 0.05


# ----------------------------------------------------------------------------------------
# pose codec
# ----------------------------------------------------------------------------------------


def test_pose_codec_vectors():
    vec = _load("pose_codec_vectors.safetensors")
    hw = tuple(int(x) for x in vec["image_size_hw"])
    extr, K = pose_encoding_to_extri_intri(vec["pose_enc"], hw)
    assert extr.shape == (1, 6, 3, 4) and K.shape == (1, 6, 3, 3)
    assert rel_err(extr, vec["extrinsic"]) <= TOL
    assert rel_err(K, vec["intrinsic"]) <= TOL
    enc = extri_intri_to_pose_encoding(vec["extrinsic"], vec["intrinsic"], hw)
    assert rel_err(enc, vec["pose_enc_roundtrip"]) <= TOL
    assert (enc[..., 6] >= 0).all()


# ----------------------------------------------------------------------------------------
# preprocessing
# ----------------------------------------------------------------------------------------

PNGS = [REF / "synthetic_landscape_640x480.png", REF / "synthetic_portrait_480x640_rgba.png"]


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_preprocess_exact(mode):
    vec = _load("preprocess_vectors.safetensors")
    imgs = load_and_preprocess_images(PNGS, mode=mode)
    assert imgs.dtype == torch.float32
    assert torch.equal(imgs, vec[f"{mode}_both_u8"].to(torch.float32) / 255)


def test_preprocess_square_exact():
    vec = _load("preprocess_vectors.safetensors")
    imgs, coords = load_and_preprocess_images_square(PNGS, target_size=224)
    assert torch.equal(imgs, vec["square224_both_u8"].to(torch.float32) / 255)
    assert torch.equal(coords, vec["square224_original_coords"])


def test_preprocess_single_matches_case_e():
    e = _load("tiny_vectors_e.safetensors")["images"]
    imgs, infos = load_images([PNGS[0]])
    assert torch.equal(imgs, e)
    assert infos[0].resized_size == (518, 392) and infos[0].crop_top == 0


def test_preprocess_info_geometry():
    _, infos = load_images(PNGS, mode="crop")
    land, port = infos
    assert land.orig_size == (640, 480) and land.pad_top == 63 and land.input_size == (518, 518)
    assert port.resized_size == (518, 686) and port.crop_top == 84 and port.pad_top == 0
    _, infos = load_images(PNGS, mode="pad")
    assert infos[1].resized_size == (392, 518) and infos[1].pad_left == 63


def test_rescale_intrinsics_matches_pixel_mapping():
    """Projecting with K_work equals mapping the model-pixel projection to working pixels."""
    _, infos = load_images(PNGS, mode="crop")
    K = torch.tensor([[400.0, 0.0, 259.0], [0.0, 410.0, 259.0], [0.0, 0.0, 1.0]])
    pts = torch.tensor([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0], [0.0, 0.0, 1.0]])
    for info, work in zip(infos, [(320, 240), (480, 640)]):
        Kw = rescale_intrinsics(K, info, work)
        pm = (K @ pts.T).T
        um, vm = pm[:, 0] / pm[:, 2], pm[:, 1] / pm[:, 2]
        sx = work[0] / info.resized_size[0]
        sy = work[1] / info.resized_size[1]
        uw = (um - info.pad_left + 0.5) * sx - 0.5
        vw = (vm - info.pad_top + info.crop_top + 0.5) * sy - 0.5
        pw = (Kw @ pts.T).T
        torch.testing.assert_close(pw[:, 0] / pw[:, 2], uw)
        torch.testing.assert_close(pw[:, 1] / pw[:, 2], vw)
    # identity: no crop/pad and working size == model size
    _, (info,) = load_images([PNGS[0]])
    torch.testing.assert_close(rescale_intrinsics(K, info, (518, 392)), K)


def test_resample_maps_to_working():
    _, infos = load_images(PNGS, mode="crop")
    H = W = 518
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    lin = (2.0 + 0.01 * u + 0.003 * v)[None].repeat(2, 1, 1)  # linear in model pixels
    for interp in ("bilinear", "nearest"):
        maps, valid = resample_maps_to_working(lin[..., None], infos, (480, 640), interp=interp)
        assert maps.shape == (2, 640, 480, 1) and valid.shape == (2, 640, 480)
        assert (maps[..., 0][~valid] == 0).all()
    # landscape (padded rows 0..62 and 455..517 in the model input): every working pixel valid
    maps, valid = resample_maps_to_working(lin[:1], infos[0], (640, 480))
    assert valid.all()
    # portrait, crop mode: the top and bottom rows were cut off -> invalid there
    info = infos[1]
    maps, valid = resample_maps_to_working(lin[1:], info, (480, 640))
    rows_valid = valid[0].all(dim=1)
    assert not rows_valid[0] and not rows_valid[-1] and rows_valid[320]
    assert valid[0].any(dim=1).equal(rows_valid)  # whole rows, never partial
    n_invalid = int((~rows_valid).sum())
    assert abs(n_invalid - round(168 / 686 * 640)) <= 2
    # bilinear sampling of a linear map is exact inside the content
    sx, sy = 480 / 518, 640 / 686
    uw = torch.arange(480, dtype=torch.float64)
    vw = torch.arange(640, dtype=torch.float64)
    um = (uw + 0.5) / sx - 0.5
    vm = (vw + 0.5) / sy - 0.5 - info.crop_top
    expect = 2.0 + 0.01 * um.clamp(0, 517)[None, :] + 0.003 * vm.clamp(0, 517)[:, None]
    torch.testing.assert_close(maps[0][valid[0]], expect[valid[0]], rtol=0, atol=1e-4)


# ----------------------------------------------------------------------------------------
# weights
# ----------------------------------------------------------------------------------------


def test_check_state_dict_strict(tiny_weights):
    model_cfg = VGGTConfig.tiny(enable_point=True)
    with torch.device("meta"):
        model = VGGT(model_cfg)
    assert len(check_state_dict(model, tiny_weights)) == 347
    # extra track-head keys are deliberately skipped
    sd = dict(tiny_weights)
    sd["track_head.feature_extractor.norm.weight"] = torch.zeros(256)
    assert "track_head.feature_extractor.norm.weight" not in check_state_dict(model, sd)
    # a renamed key: one missing and one unexpected, both named in the error
    sd = dict(tiny_weights)
    sd["aggregator.frame_blocks.0.attn.qnorm.weight"] = sd.pop("aggregator.frame_blocks.0.attn.q_norm.weight")
    with pytest.raises(WeightsError) as ei:
        check_state_dict(model, sd)
    msg = str(ei.value)
    assert "missing keys (1): aggregator.frame_blocks.0.attn.q_norm.weight" in msg
    assert "unexpected keys (1): aggregator.frame_blocks.0.attn.qnorm.weight" in msg
    # a missing key
    sd = dict(tiny_weights)
    del sd["camera_head.empty_pose_tokens"]
    with pytest.raises(WeightsError, match="missing keys"):
        check_state_dict(model, sd)
    # a wrong shape
    sd = dict(tiny_weights)
    sd["depth_head.norm.weight"] = torch.zeros(3)
    with pytest.raises(WeightsError, match="shape mismatches"):
        check_state_dict(model, sd)
    # point head disabled: its keys are skipped, but still required when enabled
    with torch.device("meta"):
        no_point = VGGT(VGGTConfig.tiny(enable_point=False))
    assert len(check_state_dict(no_point, tiny_weights)) == 347 - 62
    sd = {k: v for k, v in tiny_weights.items() if not k.startswith("point_head.")}
    check_state_dict(no_point, sd)
    with pytest.raises(WeightsError, match="point_head"):
        check_state_dict(model, sd)


def test_load_vggt_files(tmp_path, tiny_weights):
    from safetensors.torch import save_file

    cfg = VGGTConfig.tiny()
    st = tmp_path / "model.safetensors"
    save_file(tiny_weights, str(st))
    pt = tmp_path / "model.pt"
    sd = dict(tiny_weights)
    sd["track_head.tracker.conf_predictor.0.bias"] = torch.zeros(1)  # like the real checkpoint
    torch.save(sd, pt)
    vec = _load("tiny_vectors_d.safetensors")
    for path in (st, pt):
        model = load_vggt(path, "cpu", enable_point=True, config=cfg)
        assert model.point_head is not None and not model.training
        assert not any(p.requires_grad for p in model.parameters())
        out, _ = _run(model, vec["images"])
        assert rel_err(out["world_points"], vec["world_points"]) <= TOL
        assert rel_err(out["pose_enc"], vec["pose_enc"]) <= TOL
    model = load_vggt(st, "cpu", config=cfg)
    assert model.point_head is None
    # wrapped {"model": state_dict} checkpoints are unwrapped
    wrapped = tmp_path / "wrapped.pt"
    torch.save({"model": tiny_weights}, wrapped)
    assert len(read_state_dict(wrapped)) == 347


@pytest.mark.parametrize("name,payload", [("bad.pt", b"not a checkpoint" * 10), ("bad.safetensors", b"\x10\x00garbage")])
def test_corrupt_weights(tmp_path, name, payload):
    bad = tmp_path / name
    bad.write_bytes(payload)
    with pytest.raises(WeightsError) as ei:
        load_vggt(bad, "cpu", config=VGGTConfig.tiny())
    msg = str(ei.value)
    assert str(bad) in msg and "--vggt-weights" in msg and ENV_VAR in msg


def test_truncated_weights(tmp_path, tiny_weights):
    pt = tmp_path / "model.pt"
    torch.save(tiny_weights, pt)
    data = pt.read_bytes()
    pt.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match="could not read"):
        read_state_dict(pt)


def test_resolve_weights(tmp_path, monkeypatch):
    for var in (ENV_VAR, "HF_HOME", "HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert resolve_weights(None) is None
    with pytest.raises(WeightsError, match="--vggt-weights"):
        resolve_weights(tmp_path / "missing.pt")
    f = tmp_path / "w.pt"
    f.write_bytes(b"x")
    assert resolve_weights(str(f)) == f
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "nope.pt"))
    with pytest.raises(WeightsError, match=ENV_VAR):
        resolve_weights(None)
    monkeypatch.setenv(ENV_VAR, str(f))
    assert resolve_weights(None) == f
    monkeypatch.delenv(ENV_VAR)
    # Hugging Face cache layout (blobs + snapshot symlinks), commercial repo
    hub = tmp_path / "hf" / "hub" / "models--facebook--VGGT-1B-Commercial"
    (hub / "blobs").mkdir(parents=True)
    (hub / "blobs" / "abc").write_bytes(b"x")
    snap = hub / "snapshots" / "rev1"
    snap.mkdir(parents=True)
    (snap / "model.pt").symlink_to(hub / "blobs" / "abc")
    (hub / "refs").mkdir()
    (hub / "refs" / "main").write_text("rev1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    assert resolve_weights(None) == snap / "model.pt"
    # the non-commercial repo wins; safetensors preferred; broken symlinks ignored
    snap2 = tmp_path / "hf" / "hub" / "models--facebook--VGGT-1B" / "snapshots" / "r2"
    snap2.mkdir(parents=True)
    (snap2 / "model.safetensors").symlink_to(tmp_path / "does-not-exist")
    assert resolve_weights(None) == snap / "model.pt"
    (snap2 / "model.pt").write_bytes(b"x")
    assert resolve_weights(None) == snap2 / "model.pt"


def test_load_vggt_no_weights(tmp_path, monkeypatch):
    for var in (ENV_VAR, "HF_HOME", "HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(WeightsError, match="no VGGT weights found"):
        load_vggt(None, "cpu")


def test_bench_quick(tmp_path):
    """The GPU benchmark script's CPU smoke mode runs and writes its JSON (in-process)."""
    import importlib.util
    import json

    script = Path(__file__).resolve().parents[1] / "examples" / "bench_vggt.py"
    spec = importlib.util.spec_from_file_location("bench_vggt", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "bench.json"
    argv = ["--quick", "--frames", "2", "--height", "28", "--width", "42", "--warmup", "1", "--repeats", "1"]
    argv += ["--modes", "fp32"]  # the bf16 CPU path is covered by test_bf16_autocast_cpu_smoke
    assert mod.main(argv + ["--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["config"] == "tiny"
    assert [r["mode"] for r in data["results"]] == ["fp32"]
    assert all(r["median_s"] > 0 and r["output_finite"] for r in data["results"])


def test_config_replace_keeps_frozen():
    cfg = VGGTConfig()
    assert replace(cfg, enable_point=True).enable_point and not cfg.enable_point
    with pytest.raises(Exception):
        cfg.depth = 3  # type: ignore[misc]


@pytest.mark.gpu
@pytest.mark.parametrize("case", ["a", "c", "e"])
def test_reference_vectors_cuda(case, tiny_weights):
    """Same criterion on CUDA in float32 (TF32 off), and a bf16-autocast sanity check."""
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    dev = torch.device("cuda")
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        model = VGGT(VGGTConfig.tiny(enable_point=True))
        model.load_state_dict(tiny_weights, strict=True)
        model = model.eval().to(dev)
        vec = _load(f"tiny_vectors_{case}.safetensors")
        images = vec["images"].to(dev)
        out, debug = _run(model, images, keep_all_layers=True)
        mine = {k: v.cpu() for k, v in _collect(out, debug, tuple(images.shape[-2:])).items() if torch.is_tensor(v)}
        for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "aggregated_tokens.3"):
            assert rel_err(mine[key], vec[key]) <= TOL, key
        with torch.no_grad():
            amp = model(images, autocast_dtype=torch.bfloat16)
        assert amp["depth"].dtype == torch.float32
        assert rel_err(amp["pose_enc"].cpu(), vec["pose_enc"]) < 0.1
        assert rel_err(amp["depth"].cpu(), vec["depth"]) < 0.05
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old
