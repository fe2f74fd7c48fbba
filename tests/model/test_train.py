"""`speechact train`: the three stages end to end on real BEAT2 slices, overfitting, checkpoints
with their configs, resume, and configs that do not fit the data."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from speechact.driver.cli import main as cli_main
from speechact.errors import InputError
from speechact.model import checkpoint as ckpt
from speechact.model.body.models import KEYPOINT_JOINTS
from speechact.model.features import MfccConfig, mfcc_frames
from speechact.model.train import train_stage
from tests.conftest import TAKE1, TAKE2
from tests.model.tolerance import assert_f32_close, torch_reductions

# A few real windows: 32 frames every 64 of the 240 training frames of each take = 8 windows,
# all in one batch, so the step-1 and last-step training losses are over the same data.
OVERFIT = {
    "model": "tiny",
    "seed": 0,
    "data": {"window_frames": 32, "stride_frames": 64, "holdout_frac": 0.2, "mirror": False},
    "vqvae": {
        "lr": 3.0e-3,
        "batch_size": 8,
        "max_steps": 1,
        "val_every": 0,
        "val_clips": 1,
        "val_max_frames": 60,
    },
    "translator": {
        "lr": 3.0e-3,
        "batch_size": 8,
        "max_steps": 1,
        "val_every": 0,
        "val_clips": 1,
        "queue_size": 64,
    },
    "face": {"lr": 3.0e-3, "batch_size": 8, "max_steps": 1, "val_every": 0, "val_clips": 1},
}
STEPS = {"vqvae": 300, "translator": 120, "face": 120}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def flat_beat2(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for src in (TAKE1, TAKE2):
        for ext in (".npz", ".wav"):
            shutil.copy(src.with_suffix(ext), root / (src.name + ext))
    return root


def write_recipe(path: Path, recipe: dict) -> Path:
    path.write_text(yaml.safe_dump(recipe))
    return path


def metrics(run: Path, stage: str) -> dict:
    return json.loads((run / f"{stage}.json").read_text())["metrics"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_torch_thread):
    """All three stages: one step, then --resume to STEPS; the metrics of both."""
    root = tmp_path_factory.mktemp("train")
    data = flat_beat2(root / "beat2")
    recipe = write_recipe(root / "overfit.yaml", OVERFIT)
    run = root / "run"
    first, last = {}, {}
    for stage in ("vqvae", "translator", "face"):
        train_stage(stage, data, run, config=recipe, progress=False)
        first[stage] = metrics(run, stage)
        train_stage(stage, data, run, resume=True, max_steps=STEPS[stage], progress=False)
        last[stage] = metrics(run, stage)
    return {"data": data, "run": run, "first": first, "last": last}


def test_each_stage_overfits_a_few_real_windows(trained):
    first, last = trained["first"], trained["last"]
    assert last["vqvae"]["train_pts"] < first["vqvae"]["train_pts"] / 4
    assert last["vqvae"]["train_gp"] < first["vqvae"]["train_gp"] / 2
    assert last["vqvae"]["train_ppl"] > 4  # the codebook is in use, not collapsed
    assert last["translator"]["train_ce"] < first["translator"]["train_ce"] / 10
    assert last["translator"]["train_acc"] > 0.9
    assert last["translator"]["train_con"] > 0  # the queue held negatives from the other take
    assert last["face"]["train_expr"] < first["face"]["train_expr"] / 10
    for stage in STEPS:
        assert "val_" + {"vqvae": "points_l1_m", "translator": "ce", "face": "expr_mse"}[stage] in last[stage]


def test_checkpoints_carry_their_config_and_rebuild_the_models(trained):
    run = trained["run"]
    vq_blob = ckpt.load_checkpoint(run, "vqvae")
    tr_blob = ckpt.load_checkpoint(run / "translator.pt", "translator")
    face_blob = ckpt.load_checkpoint(run, "face")
    for blob, stage in ((vq_blob, "vqvae"), (tr_blob, "translator"), (face_blob, "face")):
        assert blob["format"] == "speechact-checkpoint" and blob["format_version"] == 1
        assert blob["step"] == STEPS[stage]
        c = blob["config"]
        assert c["speakers"] == [[2, "scott"]]
        assert c["fps"] == 30 and c["w_m"] == 4
        assert c["features"] == MfccConfig().to_dict()
        assert c["recipe"]["data"]["window_frames"] == 32
        assert json.loads((run / f"{stage}.json").read_text())["config"] == c
    c = vq_blob["config"]
    assert c["body_model"] == "mannequin-x"
    assert len(c["points"]["indices"]) == 16 and c["points"]["keypoints"] == list(KEYPOINT_JOINTS)
    assert c["vqvae"]["num_codes"] == 32 and c["vqvae"]["num_points"] == 16 + len(KEYPOINT_JOINTS)
    assert c["receptive_field_codes"] >= 2 and c["decoder_cache_size"] > 0
    assert tr_blob["config"]["translator"]["num_codes"] == 32
    assert tr_blob["config"]["translator"]["num_speakers"] == 1
    assert tr_blob["config"]["points"] == c["points"]
    vq, gp, point_set = ckpt.build_vqvae(vq_blob)
    translator = ckpt.build_translator(tr_blob)
    face = ckpt.build_face(face_blob)
    assert tr_blob["config"]["vqvae_codebook_sha256"] == ckpt.tensor_sha256(vq.codebook)
    # The whole chain from a checkpoint folder alone: audio -> codes -> points -> SMPL-X + face.
    from speechact.model.data.motion import load_wav_16k

    mfcc = torch.from_numpy(mfcc_frames(load_wav_16k(TAKE1.with_suffix(".wav")))[:64])[None]
    spk = torch.tensor([0])
    with torch.no_grad():
        codes = translator.generate(mfcc, spk)
        assert codes.shape == (1, 16) and int(codes.max()) < 32
        cache = vq.init_cache(1)
        frames = torch.cat(
            [vq.decode_step(vq.embed(codes[:, i : i + 1]), cache := cache)[0] for i in range(1)]
        )
        points = vq.decode_codes(codes)
        assert points.shape == (1, 64, point_set.num_points, 3)
        assert_f32_close(frames, points[:, :4], **torch_reductions(vq.decoder), what="step vs whole decode")
        smplx = gp(points)
        assert smplx["poses"].shape == (1, 64, 165) and torch.isfinite(smplx["poses"]).all()
        out = face(spk, mfcc=mfcc)
        assert out["expressions"].shape == (1, 64, 100)
    assert not torch.equal(vq_blob["model"]["vqvae"]["point_std"], torch.ones(()))  # statistics were set


def test_cli_trains_all_three_stages_with_the_shipped_tiny_recipe(tmp_path, capsys):
    data = flat_beat2(tmp_path / "beat2")
    out = tmp_path / "run"
    for stage in ("vqvae", "translator", "face"):
        rc = cli_main(["train", stage, "--data", str(data), "--out", str(out), "--config", "tiny",
                       "--max-steps", "3", "--no-progress"])  # fmt: skip
        assert rc == 0
        blob = ckpt.load_checkpoint(out, stage)
        assert blob["step"] == 3 and blob["config"]["recipe_source"].endswith("config/train/tiny.yaml")
    assert "checkpoint" in capsys.readouterr().out


def test_vqvae_trains_on_a_user_supplied_smplx_file(tmp_path):
    """--body-model: hybrid points on an SMPL-X model file (a small one in the SMPL-X layout,
    through the real body-models loader), recorded in the checkpoint; a missing file fails first."""
    from tests.model.test_metrics import make_fake_smplx_npz

    data = flat_beat2(tmp_path / "beat2")
    smplx = make_fake_smplx_npz(tmp_path / "SMPLX_NEUTRAL.npz")
    out = tmp_path / "run"
    rc = cli_main(["train", "vqvae", "--data", str(data), "--out", str(out), "--config", "tiny",
                   "--max-steps", "1", "--no-progress", "--body-model", str(smplx)])  # fmt: skip
    assert rc == 0
    blob = ckpt.load_checkpoint(out, "vqvae")
    assert blob["config"]["points"]["body_model"] == "smplx"
    assert blob["config"]["recipe"]["model"]["points"]["body_model"] == str(smplx)
    missing = tmp_path / "nope" / "SMPLX_NEUTRAL.npz"
    rc = cli_main(["train", "vqvae", "--data", str(data), "--out", str(tmp_path / "r2"), "--config", "tiny",
                   "--body-model", str(missing)])  # fmt: skip
    assert rc == 2


def test_face_stage_trains_on_a_frozen_wav2vec2(tmp_path):
    from tests.model.test_face import tiny_wav2vec2

    w2v = tiny_wav2vec2(tmp_path / "w2v")
    data = flat_beat2(tmp_path / "beat2")
    train_stage("face", data, tmp_path / "run", config="tiny", max_steps=2, wav2vec2=w2v, progress=False)
    blob = ckpt.load_checkpoint(tmp_path / "run", "face")
    assert blob["config"]["face"]["encoder"] == "wav2vec2"
    assert blob["config"]["face"]["wav2vec2_dir"] == w2v
    assert not any(k.startswith("encoder.wav2vec2.") for k in blob["model"]["face"])
    assert ckpt.build_face(blob).cfg.encoder == "wav2vec2"


@pytest.fixture
def data_dir(tmp_path):
    return flat_beat2(tmp_path / "beat2")


def bad(tmp_path, **changes) -> Path:
    recipe = yaml.safe_load(yaml.safe_dump(OVERFIT))
    for dotted, value in changes.items():
        section, key = dotted.split("__")
        recipe[section][key] = value
    return write_recipe(tmp_path / "bad.yaml", recipe)


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"data__window_frames": 30}, "data.window_frames = 30 is not a multiple of vqvae.w_m"),
        ({"data__window_frames": 400}, "data.window_frames = 400 is longer than the longest training take"),
        ({"vqvae__batch_size": 9}, "vqvae.batch_size = 9"),
        ({"vqvae__lr": "1e-4"}, "vqvae.lr: expected a number"),
        ({"vqvae__learning_rate": 0.1}, "unknown key vqvae.learning_rate"),
        ({"data__holdout_frac": 1.5}, "data.holdout_frac"),
    ],
)
def test_a_config_that_does_not_fit_fails_before_training_naming_the_key(tmp_path, data_dir, changes, key):
    run = tmp_path / "run"
    with pytest.raises(InputError, match=key.replace(".", r"\.").replace("(", r"\(")):
        train_stage("vqvae", data_dir, run, config=bad(tmp_path, **changes), progress=False)
    assert not (run / "vqvae.pt").exists()


def test_model_sizes_that_do_not_fit_name_the_key(tmp_path, data_dir):
    model = yaml.safe_load((Path(__file__).parents[2] / "config/model/tiny.yaml").read_text())
    model["vqvae"]["num_codes"] = 500  # 480 training frames / 4 = 120 code positions
    recipe = dict(OVERFIT, model=model)
    with pytest.raises(InputError, match=r"vqvae\.num_codes = 500"):
        train_stage("vqvae", data_dir, tmp_path / "run", config=write_recipe(tmp_path / "a.yaml", recipe))
    model["vqvae"]["num_codes"] = 32
    model["points"]["num_surface"] = 10**6
    with pytest.raises(InputError, match=r"points\.num_surface = 1000000"):
        train_stage("vqvae", data_dir, tmp_path / "run", config=write_recipe(tmp_path / "b.yaml", recipe))
    model["points"]["num_surface"] = 16
    model["vqvae"]["num_points"] = 68
    with pytest.raises(InputError, match=r"vqvae\.num_points is derived"):
        train_stage("vqvae", data_dir, tmp_path / "run", config=write_recipe(tmp_path / "c.yaml", recipe))


def test_translator_refuses_a_vqvae_of_another_size_and_resume_refuses_a_changed_recipe(tmp_path, data_dir):
    run = tmp_path / "run"
    train_stage("vqvae", data_dir, run, config=write_recipe(tmp_path / "r.yaml", OVERFIT), progress=False)
    model = yaml.safe_load((Path(__file__).parents[2] / "config/model/tiny.yaml").read_text())
    model["vqvae"]["num_codes"] = 64
    other = write_recipe(tmp_path / "other.yaml", dict(OVERFIT, model=model))
    with pytest.raises(InputError, match=r"vqvae\.num_codes = 64, but the VQ-VAE checkpoint"):
        train_stage("translator", data_dir, run, config=other, progress=False)
    assert not (run / "translator.pt").exists()
    with pytest.raises(
        InputError, match=r"--resume: .* was trained with model\.\w+\.num_codes = 32, the config says 64"
    ):
        train_stage("vqvae", data_dir, run, config=other, resume=True, max_steps=5)
    with pytest.raises(InputError, match="no checkpoint"):
        train_stage("face", data_dir, run, resume=True)


def test_console_script_prints_one_line_and_exits_2_on_a_bad_config(tmp_path, data_dir):
    recipe = bad(tmp_path, data__window_frames=30)
    cmd = [sys.executable, "-m", "speechact.driver.cli", "train", "vqvae", "--data", str(data_dir),
           "--out", str(tmp_path / "run"), "--config", str(recipe)]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "data.window_frames = 30" in lines[0]
    assert "Traceback" not in r.stderr


def test_help_teaches(capsys):
    with pytest.raises(SystemExit):
        cli_main(["train", "--help"])
    text = capsys.readouterr().out
    for word in ("vqvae", "translator", "face", "--resume", "torchrun", "--wav2vec2", "--max-steps"):
        assert word in text


def test_stage_settings_reach_the_checkpoint_numerically(trained):
    """Normalisation statistics come from the training data, not from defaults."""
    blob = ckpt.load_checkpoint(trained["run"], "translator")
    mean = blob["model"]["translator"]["mfcc_mean"].numpy()
    assert np.abs(mean).max() > 1.0  # MFCC c0 is in dB-like units, far from the identity default


# --- exposure bias and warm-state training --------------------------------------------------


def test_translator_validates_free_running_beside_teacher_forcing(trained):
    last = trained["last"]["translator"]
    for key in ("val_free_acc", "val_free_repeat", "val_gt_repeat"):
        assert 0.0 <= last[key] <= 1.0, key
    assert last["val_free_hold_s"] >= 4 / 30  # one window at least
    assert last["val_free_speed_ratio"] > 0.0


class _Windows:
    """What TakeWalkSampler reads of a Beat2Windows: clips, window, stride, starts."""

    def __init__(self, lengths, window, stride):
        self.window_frames, self.stride_frames = window, stride
        self.clips = [{"poses": np.zeros((n, 1))} for n in lengths]
        self.starts = [(c, s) for c, n in enumerate(lengths) for s in range(0, n - window + 1, stride)]


def test_take_walk_sampler_gives_each_row_consecutive_windows_and_ranks_disjoint_lanes():
    from speechact.model.train import TakeWalkSampler

    ds = _Windows([700, 530, 900, 260], window=64, stride=4)
    ranks = [TakeWalkSampler(ds, 3, 2, r, seed=1) for r in range(2)]
    batches = [list(s) for s in ranks]
    assert len(batches[0]) == len(batches[1]) == len(ranks[0]) >= 4
    seen = [i for b in batches for batch in b for i in batch]
    assert len(seen) == len(set(seen))  # no window twice in an epoch, over both ranks
    jumps = 0
    for rows in batches:
        for b in range(3):
            lane = [ds.starts[batch[b]] for batch in rows]
            for (c0, s0), (c1, s1) in zip(lane, lane[1:]):
                jumps += not (c1 == c0 and s1 == s0 + 64)
    assert jumps <= 6  # a lane leaves a clip at most a few times; otherwise window after window
    assert batches[0] == list(TakeWalkSampler(ds, 3, 2, 0, seed=1))  # reproducible from the seed
    ranks[0].set_epoch(1)
    assert list(ranks[0]) != batches[0]  # another order and grid offset each epoch
    with pytest.raises(InputError, match="carry_state"):
        TakeWalkSampler(_Windows([128], 64, 4), 4, 1, 0, seed=0)


def _warm_recipe(tmp_path, **translator) -> Path:
    recipe = yaml.safe_load(yaml.safe_dump(OVERFIT))
    recipe["translator"].update(batch_size=2, **translator)
    return write_recipe(tmp_path / "warm.yaml", recipe)


def test_translator_carries_the_retention_state_across_consecutive_windows(trained, tmp_path):
    """carry_state: a row whose window follows its last one starts from the state that window
    left (and from its last code), and only cold rows lose their warm-up codes from the loss."""
    from speechact.model.train import Dist, TranslatorStage, _to, scan_data
    from speechact.model.train_config import load_recipe

    recipe = load_recipe(
        _warm_recipe(tmp_path, window_frames=64, warmup_codes=4, carry_state=True, prev_code_replace=0.5)
    )
    data = scan_data(trained["data"], recipe)
    world = Dist(0, 1, torch.device("cpu"), False)
    st = TranslatorStage(recipe, data, world, tmp_path / "run", trained["run"])
    walk = st.batch_sampler(world, recipe.seed)
    items = [_to(torch.utils.data.default_collate([st.train_set[i] for i in b]), world.device) for b in walk]
    assert len(items) >= 2
    st.net.train()
    torch.manual_seed(0)
    st.loss(st.net, items[0])
    st.after_step({})
    cont = st._rows_continuing(items[1])
    assert cont.any()
    carried = st._carry["state"]
    assert carried.abs().sum() > 0
    st.net.eval()  # no dropout: compare the warm loss with the same batch from a cold state

    def loss() -> float:
        torch.manual_seed(1)  # the same previous-code replacement each time
        with torch.no_grad():
            return float(st.loss(st.net, items[1])[0])

    warm = loss()
    st._carry = None
    cold = loss()
    assert abs(warm - cold) > 1e-4
    st.t = dataclasses.replace(st.t, warmup_codes=0)  # the cold rows' first 4 codes count again
    assert abs(loss() - cold) > 1e-4


def test_translator_trains_on_long_windows_with_warm_up_and_carried_state(trained, tmp_path):
    recipe = _warm_recipe(tmp_path, window_frames=64, warmup_codes=4, carry_state=True, prev_code_replace=0.5)
    out = tmp_path / "run"
    train_stage(
        "translator", trained["data"], out, config=recipe, vqvae=trained["run"], max_steps=3, progress=False
    )
    blob = ckpt.load_checkpoint(out, "translator")
    t = blob["config"]["recipe"]["translator"]
    assert (t["window_frames"], t["warmup_codes"], t["carry_state"], t["prev_code_replace"]) == (
        64,
        4,
        True,
        0.5,
    )
    assert blob["step"] == 3 and np.isfinite(blob["metrics"]["train_ce"])
    train_stage(
        "translator", trained["data"], out, resume=True, vqvae=trained["run"], max_steps=4, progress=False
    )
    assert ckpt.load_checkpoint(out, "translator")["step"] == 4


def test_a_checkpoint_from_before_the_new_keys_resumes(trained, tmp_path):
    """Recipes stored without prev_code_replace / window_frames / ... resume with the defaults."""
    out = tmp_path / "run"
    shutil.copytree(trained["run"], out, ignore=shutil.ignore_patterns("cache"))
    path = out / "translator.pt"
    blob = torch.load(path, weights_only=True)
    for key in ("prev_code_replace", "window_frames", "stride_frames", "warmup_codes", "carry_state"):
        del blob["config"]["recipe"]["translator"][key]
    torch.save(blob, path)
    train_stage(
        "translator", trained["data"], out, resume=True, max_steps=STEPS["translator"] + 1, progress=False
    )
    assert ckpt.load_checkpoint(out, "translator")["step"] == STEPS["translator"] + 1


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"prev_code_replace": 1.0}, "translator.prev_code_replace must be in [0, 1)"),
        ({"warmup_codes": 8}, "translator.warmup_codes = 8 leaves no code"),
        ({"window_frames": 30}, "translator.window_frames = 30 is not a multiple of vqvae.w_m"),
        ({"window_frames": 400}, "translator.window_frames = 400 is longer than the longest"),
        ({"warmup_codes": -1}, "translator.warmup_codes must be >= 0"),
        ({"carry_state": "yes"}, "translator.carry_state: expected true or false"),
    ],
)
def test_bad_warm_state_settings_fail_naming_the_key(trained, tmp_path, changes, key):
    with pytest.raises(InputError, match=re.escape(key)):
        train_stage("translator", trained["data"], tmp_path / "run", config=_warm_recipe(tmp_path, **changes),
                    vqvae=trained["run"], progress=False)  # fmt: skip


@pytest.mark.slow
def test_two_cpu_processes_train_the_translator_with_carried_state(tmp_path, data_dir):
    """DDP (gloo): the state-carrying forward goes through DDP, every rank walks its own lanes
    and both end with the same weights."""
    import os

    recipe = _warm_recipe(tmp_path, warmup_codes=2, carry_state=True, prev_code_replace=0.5)
    out = tmp_path / "run"
    train_stage("vqvae", data_dir, out, config=recipe, max_steps=1, progress=False)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "speechact.driver.cli", "train", "translator", "--data", str(data_dir), "--out", str(out),
           "--config", str(recipe), "--max-steps", "4", "--no-progress"]  # fmt: skip
    r = subprocess.run(
        cmd, capture_output=True, text=True, timeout=240, env=dict(os.environ, OMP_NUM_THREADS="1")
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    blob = ckpt.load_checkpoint(out, "translator")
    hashes = blob["ddp"]["param_sha256"]
    assert blob["step"] == 4 and blob["ddp"]["world_size"] == 2 and hashes[0] == hashes[1]
    assert hashes[0] == ckpt.state_sha256(blob["model"])
