"""``speechact export``: the four streaming graphs + model.json, checked, atomic; bad checkpoints."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from speechact.driver.audio import load_audio_16k
from speechact.driver.cli import main
from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model.export import export_model, load_bundle, write_random_checkpoints
from speechact.model.runtime import EXPORT_FORMAT_VERSION, GRAPHS, METADATA_FILE, OnnxRunner, generate_offline
from tests.conftest import TAKE1
from tests.fakes.tiny_model import SPEAKERS, tiny_model
from tests.model.tolerance import assert_f32_close, torch_reductions


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return tiny_model(tmp_path_factory)


def test_model_directory_layout_and_metadata(tiny):
    d = tiny.model_dir
    assert sorted(p.name for p in d.iterdir()) == sorted([*GRAPHS.values(), METADATA_FILE])
    meta = json.loads((d / METADATA_FILE).read_text())
    assert meta["format"] == "speechact-onnx" and meta["format_version"] == EXPORT_FORMAT_VERSION
    assert meta["w_m"] == 4 and meta["num_codes"] == 32 and meta["speakers"] == [list(s) for s in SPEAKERS]
    assert meta["features"]["n_mfcc"] == 64 and meta["body_model"] == "mannequin-x"
    assert meta["num_points"] == len(meta["points"]["indices"]) + len(meta["points"]["keypoints"]) == 16 + 52
    tr = meta["translator"]
    assert tr["state_shape"] == [1, 1, 2, 17, 33] and tr["head_dim"] == 16 and tr["rotary_base"] == 10000.0
    assert meta["decoder"]["cache_size"] > 0 and meta["face"]["cache_size"] > 0
    for name, file_name in GRAPHS.items():
        model = onnx.load(str(d / file_name))
        onnx.checker.check_model(model)
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        assert meta["graphs"][name]["bytes"] == (d / file_name).stat().st_size
        types = {i.data_type for i in model.graph.initializer}
        assert onnx.TensorProto.FLOAT16 not in types  # fp32 export
    sess = ort.InferenceSession(str(d / "translator_step.onnx"), providers=["CPUExecutionProvider"])
    assert all(isinstance(s, int) for i in sess.get_inputs() for s in i.shape)  # static shapes
    # state and caches are static; only the time axis of the decoder, G_P and face is symbolic
    dec = ort.InferenceSession(str(d / "decoder_step.onnx"), providers=["CPUExecutionProvider"])
    shapes = {i.name: i.shape for i in dec.get_inputs()}
    assert shapes["cache"] == [1, meta["decoder"]["cache_size"]] and isinstance(shapes["codes"][1], str)
    # nothing temporary left beside the output
    assert [p.name for p in d.parent.iterdir() if p.name.startswith(".")] == []


def test_decoder_graph_is_one_graph_for_steps_and_the_parallel_form(tiny):
    """Stepping one code at a time through decoder_step.onnx equals one long call, and torch's
    parallel decode (the whole sequence through the causal decoder at once)."""
    blob = ckpt.load_checkpoint(tiny.run_dir / "vqvae.pt", "vqvae")
    vq, _, _ = ckpt.build_vqvae(blob)
    runner = OnnxRunner(tiny.model_dir)
    codes = np.random.default_rng(3).integers(0, 32, 40)
    cache = np.zeros((1, runner.meta.decoder_cache_size), np.float32)
    steps = []
    for c in codes:
        pts, cache = runner.decode(np.array([c]), cache)
        steps.append(pts)
    whole, _ = runner.decode(codes, np.zeros_like(cache))
    with torch.no_grad():
        ref = vq.decode_codes(torch.from_numpy(codes)[None])[0].numpy()
    # float32 rounding only (tests/model/tolerance.py), sized by the decoder's own layers
    tol = torch_reductions(vq.decoder)
    assert_f32_close(np.concatenate(steps), ref, **tol, what="onnxruntime steps vs torch decode")
    assert_f32_close(whole, ref, **tol, what="onnxruntime whole vs torch decode")


def test_fp16_export_replaces_a_model_directory_and_leaves_other_folders_alone(tiny, tmp_path):
    """One export: float16 weights (smaller, close), written over an older model directory."""
    out = tmp_path / "model"
    shutil.copytree(tiny.model_dir, out)
    (out / "stale.txt").write_text("from an older export")
    summary = export_model(tiny.run_dir, out, fp16=True, progress=False)
    assert not (out / "stale.txt").exists() and (out / METADATA_FILE).is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no temporary folders left
    assert summary["weights_dtype"] == "float16" and summary["total_bytes"] == sum(summary["bytes"].values())
    graphs32 = json.loads((tiny.model_dir / METADATA_FILE).read_text())["graphs"]
    total32 = sum(g["bytes"] for g in graphs32.values())
    print(f"tiny model: fp32 {total32} bytes, fp16 {summary['total_bytes']} bytes")
    assert summary["total_bytes"] < 0.7 * total32
    assert onnx.TensorProto.FLOAT16 in {
        i.data_type for i in onnx.load(str(out / "gp.onnx")).graph.initializer
    }
    audio = load_audio_16k(TAKE1.with_suffix(".wav"))[:32000]
    a = generate_offline(OnnxRunner(out), audio)
    b = generate_offline(OnnxRunner(tiny.model_dir), audio)
    assert (a["codes"] == b["codes"]).mean() > 0.8
    assert np.abs(a["expressions"] - b["expressions"]).max() < 0.05  # the face has no codes to flip
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="not a model directory.*not replacing"):
        export_model(tiny.run_dir, other, progress=False)
    assert (other / "keep.txt").read_text() == "mine"


def test_bad_checkpoints_fail_before_anything_is_written(tiny, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny.run_dir, run)
    (run / "face.pt").unlink()
    out = tmp_path / "out"
    rc = main(["export", "--checkpoint", str(run), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "face.pt: missing" in err
    assert not out.exists()
    assert main(["export", "--checkpoint", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "checkpoint folder not found" in capsys.readouterr().err
    # a translator trained on another VQ-VAE
    other = write_random_checkpoints(tmp_path / "other", "tiny", speakers=SPEAKERS, seed=1)
    shutil.copy(other / "vqvae.pt", run / "vqvae.pt")
    shutil.copy(tiny.run_dir / "face.pt", run / "face.pt")
    with pytest.raises(InputError, match=r"translator.pt: key 'vqvae_codebook_sha256' does not match"):
        load_bundle(run)
    # speakers that differ between the translator and the face
    mixed = write_random_checkpoints(
        tmp_path / "mixed", "tiny", speakers=((1, "wayne"), (2, "scott")), seed=0
    )
    shutil.copy(mixed / "face.pt", run / "face.pt")
    shutil.copy(tiny.run_dir / "vqvae.pt", run / "vqvae.pt")
    with pytest.raises(InputError, match="speakers.*not trained together"):
        load_bundle(run)
    # not a checkpoint at all
    (run / "face.pt").write_bytes(b"garbage")
    with pytest.raises(InputError, match="face.pt: not a readable checkpoint"):
        load_bundle(run)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mixed", "other", "run"]


def test_conv_encoder_export_has_the_encoder_cache_and_the_onset_features(tmp_path_factory):
    """translator.audio_encoder conv + onset: model.json says so (features.onset, the cache size),
    the step graph takes and returns the encoder cache, and the export's own check (torch vs
    onnxruntime over a clip) passed when the directory was written."""
    from tests.fakes.tiny_model import tiny_conv_model

    conv = tiny_conv_model(tmp_path_factory)
    meta = json.loads((conv.model_dir / METADATA_FILE).read_text())
    tr = meta["translator"]
    bundle = load_bundle(conv.run_dir)
    assert tr["audio_encoder"] == "conv" and tr["lookahead_windows"] == 0
    assert tr["encoder_cache_size"] == bundle.translator.encoder_cache_size > 0
    assert meta["features"]["onset"] is True and bundle.features.onset is True
    assert tr["config"]["onset"] is True and tr["config"]["encoder_width"] == 24
    cpu = ["CPUExecutionProvider"]
    sess = ort.InferenceSession(str(conv.model_dir / "translator_step.onnx"), providers=cpu)
    ins = {i.name: i.shape for i in sess.get_inputs()}
    assert list(ins) == ["mfcc_window", "speaker", "prev_code", "state", "enc_cache", "cos", "sin"]
    assert ins["mfcc_window"] == [1, 4, 65] and ins["enc_cache"] == [1, tr["encoder_cache_size"]]
    assert [o.name for o in sess.get_outputs()] == ["logits", "new_state", "new_enc_cache"]
    face = ort.InferenceSession(str(conv.model_dir / "face_step.onnx"), providers=cpu)
    assert face.get_inputs()[0].shape[2] == 64  # the face takes the MFCC without the onset
    # a linear model's metadata keeps today's meaning
    lin = json.loads((tiny_model(tmp_path_factory).model_dir / METADATA_FILE).read_text())["translator"]
    assert (lin["audio_encoder"], lin["encoder_cache_size"], lin["lookahead_windows"]) == ("linear", 0, 0)


def test_export_writes_the_code_hold_it_is_given(tiny, tmp_path, capsys):
    """`speechact export --hold-bias 6 --hold-repeats 2`: the model's default decoding in model.json,
    which the runtime then uses; the export's own check compares the graphs without it."""
    from speechact.driver.cli import main
    from speechact.model.runtime import CodeHold

    out = tmp_path / "held"
    assert main(["export", "--checkpoint", str(tiny.run_dir), "--out", str(out), "--quiet",
                 "--hold-bias", "6", "--hold-repeats", "2"]) == 0  # fmt: skip
    meta = json.loads((out / METADATA_FILE).read_text())
    assert meta["decoding"] == {"hold_bias": 6.0, "hold_repeats": 2}
    assert OnnxRunner(out).meta.hold == CodeHold(6.0, 2)
    assert "decoding" not in json.loads((tiny.model_dir / METADATA_FILE).read_text())  # none by default
    assert main(["export", "--checkpoint", str(tiny.run_dir), "--out", str(out), "--hold-repeats", "2"]) != 0
    assert "--hold-repeats needs --hold-bias" in capsys.readouterr().err
