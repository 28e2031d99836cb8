import json

import pytest
import torch

from equimanip.commands.train import Args, build_policy_config, main
from equimanip.data import make_synthetic_store
from equimanip.policies import load_policy
from equimanip.train import load_checkpoint, read_log


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "synthetic.zarr"
    make_synthetic_store(path, n_episodes=3, episode_len=20, n_points=32)
    return path


def test_build_policy_config_overrides():
    cfg = build_policy_config(
        "dp3", "tiny", ("horizon=8", "n_action_steps=4", "unet.down_dims=[8, 16]")
    )
    assert cfg.horizon == 8 and cfg.unet.down_dims == (8, 16)
    with pytest.raises(ValueError, match="no field 'horizn'"):
        build_policy_config("dp3", "tiny", ("horizn=8",))
    with pytest.raises(ValueError, match="preset='huge'"):
        Args(policy="dp3", data="x", out="y", preset="huge")


def test_every_set_flag_on_the_command_line_is_kept():
    """`--set a --set b` and `--set a b` both give a and b: a repeated flag once kept only the
    last one (an SDP run meant as DDIM 10 trained with the DDPM scheduler, a dp run meant
    to see the wrist camera saw the gripper state only)."""
    import tyro

    argv = ["--policy", "sdp", "--data", "x", "--out", "y", "--steps", "1"]
    sets = ["--set", 'scheduler.kind="ddim"', "--set", "scheduler.num_inference_steps=4"]
    args = tyro.cli(Args, args=argv + sets + ["--set", "horizon=8", "n_action_steps=4"])
    assert args.set == (
        'scheduler.kind="ddim"',
        "scheduler.num_inference_steps=4",
        "horizon=8",
        "n_action_steps=4",
    )
    cfg = build_policy_config("sdp", "tiny", args.set)
    assert (cfg.scheduler.kind, cfg.scheduler.num_inference_steps) == ("ddim", 4)
    assert (cfg.horizon, cfg.n_action_steps) == (8, 4)
    assert tyro.cli(Args, args=argv).set == ()


# a dp3 small enough to train a few steps in a test
_TINY_DP3 = dict(
    policy="dp3",
    batch_size=8,
    preset="tiny",
    set=("horizon=8", "n_action_steps=4"),
    device="cpu",
    warmup=1,
    progress=False,
)


def test_train_cli_dp3_then_resume(tmp_path, store_path):
    out = tmp_path / "run"
    common = dict(_TINY_DP3, data=store_path, out=out, log_every=1, ckpt_every=2, lr=1e-3)
    assert main(Args(steps=2, **common)) == 0
    policy = load_policy(out / "policy", name="dp3")
    assert policy.config.horizon == 8
    assert json.loads((out / "data.json").read_text())["episodes"] == 3
    # resume keeps the saved policy config even if the command line's differs
    assert main(Args(steps=4, resume=True, **{**common, "set": ()})) == 0
    assert [r["step"] for r in read_log(out / "log.jsonl")] == [1, 2, 3, 4]
    ck = load_checkpoint(out)
    assert ck["step"] == 4
    resumed = load_policy(out / "policy")
    for k, v in resumed.state_dict().items():
        torch.testing.assert_close(v, ck["ema"][k], rtol=0, atol=0)


def test_train_cli_resume_refuses_other_data(tmp_path, store_path):
    other = tmp_path / "other.zarr"
    make_synthetic_store(other, n_episodes=2, episode_len=20, n_points=32)
    out = tmp_path / "run"
    common = dict(_TINY_DP3, out=out)
    assert main(Args(data=store_path, steps=2, **common)) == 0
    saved = (out / "data.json").read_text()
    with pytest.raises(ValueError, match="resume: episodes=2 .* started on episodes=3"):
        main(Args(data=other, steps=4, resume=True, **common))
    assert (out / "data.json").read_text() == saved  # the record of the run's data is kept
    assert load_checkpoint(out)["step"] == 2


def test_train_cli_missing_key_names_it(tmp_path):
    path = tmp_path / "s.zarr"
    make_synthetic_store(path, n_episodes=2, episode_len=20, n_points=16)
    from equimanip.data import ReplayStore, write_store

    st = ReplayStore.open(path)
    eps = [{k: v for k, v in e.items() if k != "point_cloud"} for e in st.episodes()]
    write_store(tmp_path / "nopc.zarr", eps, st.meta())
    with pytest.raises(ValueError, match="point_cloud"):
        main(
            Args(
                policy="dp3",
                data=tmp_path / "nopc.zarr",
                out=tmp_path / "r",
                steps=1,
                preset="tiny",
                device="cpu",
                progress=False,
            )
        )


def test_resume_exact_with_dp3(tmp_path, store_path):
    """The acceptance test on a real policy: DDIM noise and timesteps come from torch's RNG."""
    from equimanip.data import ReplayStore
    from equimanip.policies import make_policy
    from equimanip.train import TrainConfig, train

    cfg = build_policy_config("dp3", "tiny", ("horizon=8", "n_action_steps=4"))
    ds = make_policy(cfg).make_dataset(ReplayStore.open(store_path))
    tc = TrainConfig(
        steps=4,
        batch_size=8,
        lr=1e-3,
        warmup=1,
        ckpt_every=2,
        log_every=1,
        device="cpu",
        progress=False,
    )

    def policy():
        torch.manual_seed(0)
        p = make_policy(cfg)
        p.fit_normalizer(ds)
        return p

    def crash(step, record):
        if step == 3:
            raise KeyboardInterrupt

    train(policy(), ds, tc, tmp_path / "a", export=False)
    with pytest.raises(KeyboardInterrupt):
        train(policy(), ds, tc, tmp_path / "b", callbacks=[crash], export=False)
    train(policy(), ds, tc, tmp_path / "b", resume=True, export=False)
    a = [r["loss"] for r in read_log(tmp_path / "a" / "log.jsonl")]
    b = [r["loss"] for r in read_log(tmp_path / "b" / "log.jsonl")]
    assert len(a) == 4 and a == b
