"""PPDQN parts against hand-computed values, checkpoints, and a tiny training run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gsc_replay import results as R
from gsc_replay.cli import main
from gsc_replay.errors import ConfigError, GscError
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies import ppdqn as P
from tests.conftest import BUNDLED_DATASET, DEFAULT_DATASET


def test_pid_update_by_hand():
    pid = P.PIDLagrangian(P.PPDQNConfig(kp=2.0, ki=0.5, kd=1.0, p_smoothing=1.0))  # the paper's Eq. PID
    # episode 1: errors 3, 1 against bound 2, 2 -> Delta (1, -1), I (1, 0), D 0 (no previous)
    assert np.allclose(pid.update([3.0, 1.0], [2.0, 2.0]), [2 * 1 + 0.5 * 1, 0.0])
    # episode 2: errors 4, 3 -> Delta (2, 1), I (3, 1), D (1, 2) -> 2*2+0.5*3+1*1, 2*1+0.5*1+1*2
    assert np.allclose(pid.update([4.0, 3.0], [2.0, 2.0]), [6.5, 4.5])
    # episode 3: errors 1, 1 -> Delta (-1, -1), I (2, 0), D (0, 0) -> max(-2 + 1, 0), max(-2 + 0, 0)
    assert np.allclose(pid.update([1.0, 1.0], [2.0, 2.0]), [0.0, 0.0])
    assert np.allclose(pid.integral, [2.0, 0.0])


def test_pid_smoothed_proportional_by_hand():
    pid = P.PIDLagrangian(P.PPDQNConfig(kp=2.0, ki=0.5, kd=1.0, p_smoothing=0.5))
    # episode 1: Delta (1, -1) is the first average; as without smoothing
    assert np.allclose(pid.update([3.0, 1.0], [2.0, 2.0]), [2.5, 0.0])
    # episode 2: Delta (2, 1), average 0.5 * (2, 1) + 0.5 * (1, -1) = (1.5, 0), I (3, 1), D (1, 2)
    assert np.allclose(pid.update([4.0, 3.0], [2.0, 2.0]), [2 * 1.5 + 0.5 * 3 + 1, 0 + 0.5 * 1 + 2])
    # episode 3: Delta (-1, -1), average (0.25, -0.5), I (2, 0), D 0: a met constraint no longer zeroes lambda
    assert np.allclose(pid.update([1.0, 1.0], [2.0, 2.0]), [2 * 0.25 + 0.5 * 2, 0.0])
    with pytest.raises(ConfigError, match="p_smoothing"):
        P.PPDQNConfig(p_smoothing=0.0)


def test_integral_lagrangian_by_hand():
    pid = P.PIDLagrangian(P.PPDQNConfig(lagrangian="integral", lambda_init=1.0))
    assert np.allclose(pid.update([3.0, 0.5], [2.0, 2.0]), [2.0, 0.0])
    assert np.allclose(pid.update([2.5, 4.0], [2.0, 2.0]), [2.5, 2.0])


def test_epsilon_schedule():
    cfg = P.PPDQNConfig(episodes=11, eps_decay_fraction=1.0)
    eps = [P.epsilon(cfg, j) for j in range(11)]
    assert eps[0] == 0.99 and eps[-1] == pytest.approx(0.001)
    assert np.allclose(np.diff(eps), (0.001 - 0.99) / 10)
    cfg = P.PPDQNConfig(episodes=10, eps_decay_fraction=0.5)
    assert P.epsilon(cfg, 4) == pytest.approx(0.001) and P.epsilon(cfg, 9) == pytest.approx(0.001)


def test_td_target():
    net = torch.nn.Linear(P.STATE_DIM, 2)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.tensor([1.0, 3.0]))
    r = torch.tensor([-1.0, 0.0])
    y = P.td_targets(r, torch.zeros(2, P.STATE_DIM), 0.9, net)
    assert torch.allclose(y, torch.tensor([-1.0 + 0.9 * 3.0, 0.9 * 3.0]))


@pytest.mark.parametrize("huber", [True, False])
@pytest.mark.parametrize("batch", [64, 100])
def test_training_step_is_torchs_bit_for_bit(huber, batch):
    """The training loop's gradient step (td_gradients' written-out backward, our RMSprop) gives exactly the
    weights of the module call, loss.backward() and torch.optim.RMSprop it replaces, for both losses, with
    TD errors on both sides of the Huber loss's kink and a batch that is not a power of two."""
    torch.manual_seed(3)
    a_net, b_net = P.make_network(P.PPDQNConfig()), P.make_network(P.PPDQNConfig())
    b_net.load_state_dict(a_net.state_dict())
    opt = torch.optim.RMSprop(a_net.parameters(), lr=1e-3)
    ours = P.RMSprop(list(b_net.parameters()), lr=1e-3)
    layers = [(m.weight, m.bias) for m in b_net if isinstance(m, torch.nn.Linear)]
    loss_fn = torch.nn.functional.smooth_l1_loss if huber else torch.nn.functional.mse_loss
    g = torch.Generator().manual_seed(0)
    kinked = 0
    for _ in range(20):
        s, a = torch.randn(batch, 16, generator=g), torch.randint(0, 2, (batch,), generator=g)
        y = 3 * torch.randn(batch, generator=g)
        q = a_net(s).gather(1, a[:, None]).squeeze(1)
        kinked += int(((q - y).abs() > 1).sum())
        opt.zero_grad()
        loss_fn(q, y).backward()
        grads = P.td_gradients(s, a, y, layers, huber)
        assert all(torch.equal(p.grad, gr) for p, gr in zip(a_net.parameters(), grads, strict=True))
        opt.step()
        ours.step(grads)
    assert kinked > 100  # the Huber loss's linear part was exercised
    assert all(torch.equal(x, y) for x, y in zip(a_net.state_dict().values(), b_net.state_dict().values(),
                                                  strict=True))
    with pytest.raises(GscError, match="2 gradients for 6 parameters"):
        ours.step(grads[:2])


@pytest.mark.parametrize("state", ["staleness", "paper"])
@pytest.mark.parametrize("seeds", [1, 2])
def test_a_dqn_bank_decides_as_one_policy_per_network(state, seeds):
    """DQNBank's batched forward pass (the snapshot selection's) gives each network's DQNPolicy's replay exactly."""
    from gsc_replay.replay import replay  # noqa: PLC0415 - only this test replays

    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap").head(600)
    torch.manual_seed(3)
    nets = [P.make_network(P.PPDQNConfig(state=state)) for _ in range(3)]
    with torch.no_grad():  # small random weights, and a path that sends after a lost slot and drops after a delivery
        for k, n in enumerate(nets):
            for m in (n[0], n[2], n[4]):
                m.weight.mul_(0.1)
                m.bias.mul_(0.1)
            n[0].weight[0, 14], n[0].bias[0] = 2.0, 0.0  # column 14: the previous slot's packet was delivered
            n[2].weight[0, 0], n[2].bias[0] = 2.0, 0.0
            n[4].weight[1, 0], n[4].bias[1] = -1.0, 1.0 + 0.5 * k
    names = ("wireless", "a", "b", "c")
    bank = P.DQNBank(nets, state)
    one = replay(tr, names, range(seeds), policies=dict(zip(names[1:], bank.members, strict=True)))
    apart = replay(tr, names, range(seeds), policies={k: P.DQNPolicy(n, state=state)
                                                      for k, n in zip(names[1:], nets, strict=True)})
    assert one["variants"] == apart["variants"]
    sent = [one["variants"][k]["packets_sent"] for k in names[1:]]
    assert min(sent) > 0 and max(sent) < tr.n_slots / 2 + 10  # the policies do decide
    with pytest.raises(GscError, match="one architecture"):
        P.DQNBank([nets[0], P.make_network(P.PPDQNConfig(hidden=(64, 64), state=state))], state)


def test_a_dqn_bank_decides_in_one_call_when_episodes_run_side_by_side(monkeypatch):
    """In replay_episodes a bank's members decide in one call a slot (DQNBank.decide_all, not one decide per
    member), and each episode's records are those of one DQNPolicy per network replayed alone."""
    from gsc_replay.replay import ReplayConfig, replay, replay_episodes  # noqa: PLC0415 - only this test replays

    trajs = [load_trajectory(DEFAULT_DATASET / f"pick_place_seed{k}.mcap").head(n) for k, n in ((0, 500), (1, 350))]
    torch.manual_seed(5)
    nets = [P.make_network(P.PPDQNConfig()) for _ in range(3)]
    with torch.no_grad():  # as above: a path that sends after a lost slot and drops after a delivery
        for k, n in enumerate(nets):
            for m in (n[0], n[2], n[4]):
                m.weight.mul_(0.1)
                m.bias.mul_(0.1)
            n[0].weight[0, 14], n[0].bias[0] = 2.0, 0.0
            n[2].weight[0, 0], n[2].bias[0] = 2.0, 0.0
            n[4].weight[1, 0], n[4].bias[1] = -1.0, 1.0 + 0.5 * k
    names = ("wireless", "a", "b", "c")
    calls = {"all": 0, "member": 0}
    decide_all, member_decide = P.DQNBank.decide_all, P._BankMember.decide

    def count(key, f):
        def wrapped(*a, **k):
            calls[key] += 1
            return f(*a, **k)
        return wrapped
    monkeypatch.setattr(P.DQNBank, "decide_all", count("all", decide_all))
    monkeypatch.setattr(P._BankMember, "decide", count("member", member_decide))
    seeds = [[0, 1], [2, 3]]
    side = replay_episodes(trajs, names, seeds, ReplayConfig(),
                           [dict(zip(names[1:], P.DQNBank(nets).members, strict=True)) for _ in trajs])
    assert calls == {"all": 500 + 350, "member": 0}  # one call per episode and slot
    for tr, ss, got in zip(trajs, seeds, side, strict=True):
        apart = replay(tr, names, ss, policies={k: P.DQNPolicy(n) for k, n in zip(names[1:], nets, strict=True)})
        assert got == {v: apart["variants"][v]["per_seed"] for v in names}
    sent = [r["packets_sent"] for k in names[1:] for r in side[0][k]]
    assert min(sent) > 0 and max(sent) < 500 / 2 + 10  # the policies do decide


def test_memory_add_across_the_ring_end_matches_the_modular_index():
    m = P.ReplayMemory(5, np.random.default_rng(0), dim=2)
    m.add(np.ones((4, 2)), np.arange(4), np.arange(4.0), np.ones((4, 2)))  # slots 0-3 (a slice)
    m.add(np.full((3, 2), 2.0), np.array([7, 8, 9]), np.zeros(3), np.full((3, 2), 2.0))  # 4, 0, 1 (wraps)
    assert m.a.tolist() == [8, 9, 2, 3, 7] and m.pos == 2 and m.n == 5
    assert m.s[:, 0].tolist() == [2.0, 2.0, 1.0, 1.0, 2.0]


def test_network_matches_the_paper_layout():
    net = P.make_network(P.PPDQNConfig(state="paper"))
    shapes = [tuple(p.shape) for p in net.parameters()]
    assert shapes == [(128, 15), (128,), (128, 128), (128,), (2, 128), (2,)]
    # the default state adds the slots since the last ACK'd packet: one more input
    assert tuple(P.make_network(P.PPDQNConfig()).state_dict()["0.weight"].shape) == (128, 16)


def test_memory_relabels_costs_with_current_multipliers():
    m = P.ReplayMemory(4, np.random.default_rng(0), dim=2)
    m.add(np.zeros((4, 2)), np.zeros(4, int), np.full(4, -0.5), np.zeros((4, 2)),
          costs=np.tile([2.0, 4.0], (4, 1)), lam=np.array([1.0, 0.5]))
    _, _, stored, _ = m.sample(8)
    assert np.allclose(stored, -0.5 - (1.0 * 2 + 0.5 * 4))  # the multipliers in force when stored
    _, _, now, _ = m.sample(8, lam=[0.25, 0.0], normalise=True)
    assert np.allclose(now, (-0.5 - 0.25 * 2) / 1.25)  # today's multipliers, objective / (1 + sum lambda)


def test_replay_memory_ring():
    m = P.ReplayMemory(5, np.random.default_rng(0))
    for k in range(3):
        m.add(np.full((3, 15), k), np.array([k, k, k]), np.full(3, float(k)), np.full((3, 15), k))
    assert m.n == 5 and m.pos == 4
    assert m.a.tolist() == [1, 2, 2, 2, 1]  # slots 0-2 <- 0, then 3, 4, 0 <- 1, then 1-3 <- 2
    _s, a, r, _s2 = m.sample(50)
    assert set(a.tolist()) <= {1, 2} and np.all(r == a)


def test_constraints():
    assert R.parse_constraint("strict").delta_q == pytest.approx(2e-5)
    assert R.parse_constraint("relaxed").delta_dq == pytest.approx(5e-4)
    c = R.parse_constraint("0.01:0.03")
    assert (c.angle_pct, c.velocity_pct, c.name) == (0.01, 0.03, "custom(0.01,0.03)")
    for bad in ("loose", "1", "a:b", "-1:2", "0:1", "0.01,0.03", "1:2:3"):
        with pytest.raises(ConfigError):
            R.parse_constraint(bad)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    net = P.make_network(P.PPDQNConfig())
    P.save_checkpoint(tmp_path / "p.pt", net, {"task": "pick_place", "config": P.PPDQNConfig().as_dict()})
    back, side = P.load_checkpoint(tmp_path / "p.pt", task="pick_place")
    x = torch.randn(4, 16)
    assert torch.equal(back(x), net(x)) and side["state_layout"] == P.STATE_LAYOUTS["staleness"]
    with pytest.raises(GscError, match="uses the 'staleness' state layout, not 'paper'"):
        P.load_checkpoint(tmp_path / "p.pt", state="paper")
    with pytest.raises(GscError, match="trained on task 'pick_place', not 'push_pull'"):
        P.load_checkpoint(tmp_path / "p.pt", task="push_pull")
    side_path = tmp_path / "p.pt.json"
    meta = json.loads(side_path.read_text())
    side_path.write_text(json.dumps({**meta, "state_layout": "q[7]"}))
    with pytest.raises(GscError, match="state layout 'q\\[7\\]'"):
        P.load_checkpoint(tmp_path / "p.pt")
    side_path.write_text(json.dumps(meta))
    (tmp_path / "p.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(GscError, match="cannot be read"):
        P.load_checkpoint(tmp_path / "p.pt")
    with pytest.raises(GscError, match="missing"):
        P.load_checkpoint(tmp_path / "none.pt")


def test_tiny_training_run_records_curves():
    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap")
    short = dataclasses.replace(tr, t_ns=tr.t_ns[:400], q=tr.q[:400], dq=tr.dq[:400], tau=None,
                                gripper_width=tr.gripper_width[:400], gripper_closed=tr.gripper_closed[:400],
                                force=tr.force[:400], object_position=tr.object_position[:400], phase=tr.phase[:400])
    cfg = P.PPDQNConfig(episodes=3, parallel=2, memory=1000)
    res = P.train([short], R.CONSTRAINTS["strict"], cfg, channel_seeds=iter(range(100, 200)))
    assert [c["episode"] for c in res.curves] == [0, 1, 2]
    assert res.curves[0]["epsilon"] == 0.99 and res.curves[0]["lambda1"] == 0.0
    assert res.curves[1]["lambda2"] == res.curves[0]["lambda2_next"]
    assert all(c["gradient_steps"] > 0 for c in res.curves[1:])
    assert res.curves[0]["channel_seeds"] == [100, 101] and res.curves[2]["channel_seeds"] == [104, 105]
    again = P.train([short], R.CONSTRAINTS["strict"], cfg, channel_seeds=iter(range(100, 200)))
    assert [c["return"] for c in again.curves] == [c["return"] for c in res.curves]  # one seed fixes everything


def test_target_margin_lowers_the_pids_bound(monkeypatch):
    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap").head(300)
    seen = []
    real = P.PIDLagrangian.update

    def spy(self, mean_error, bound):
        seen.append((np.asarray(mean_error, float), np.asarray(bound, float)))
        return real(self, mean_error, bound)

    monkeypatch.setattr(P.PIDLagrangian, "update", spy)
    for m in (1.0, 0.7):
        P.train([tr], R.CONSTRAINTS["strict"], P.PPDQNConfig(episodes=1, parallel=2, memory=1000, target_margin=m),
                channel_seeds=iter(range(100, 200)))
    (e1, b1), (e2, b2) = seen
    # the same first episode (lambda 0, same seeds); the bound, in units of the allowed increase, is Wireless + m
    assert np.array_equal(e1, e2)
    assert np.allclose(b1 - b2, 0.3)


def test_weight_average_is_the_moving_average_of_the_online_weights(monkeypatch):
    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap").head(400)
    base = {"episodes": 2, "parallel": 2, "memory": 1000, "select": "last"}
    after_steps: list[list[torch.Tensor]] = []
    real = P.RMSprop.step

    def spy(self, grads):
        real(self, grads)
        after_steps.append([x.detach().clone() for x in self.params])

    monkeypatch.setattr(P.RMSprop, "step", spy)
    off = P.train([tr], R.CONSTRAINTS["strict"], P.PPDQNConfig(**base, weight_average=0.0),
                  channel_seeds=iter(range(100, 200)))
    online = [x.detach().clone() for x in off.net.parameters()]
    n_off = len(after_steps)
    after_steps.clear()
    on = P.train([tr], R.CONSTRAINTS["strict"], P.PPDQNConfig(**base, weight_average=0.9),
                 channel_seeds=iter(range(100, 200)))
    # the average changes no decision and no gradient step of the online network
    assert [c["return"] for c in on.curves] == [c["return"] for c in off.curves]
    assert len(after_steps) == n_off > 10
    assert all(torch.equal(a, b) for a, b in zip(after_steps[-1], online, strict=True))
    # the kept network is the average by hand: from the initial weights, 0.9 old + 0.1 new after every step
    torch.manual_seed(0)
    avg = [x.detach().double() for x in P.make_network(P.PPDQNConfig()).parameters()]
    for weights in after_steps:
        avg = [0.9 * a + 0.1 * w.double() for a, w in zip(avg, weights, strict=True)]
    kept = [x.detach().double() for x in on.net.parameters()]
    assert all(torch.allclose(k, a, rtol=0, atol=1e-6) for k, a in zip(kept, avg, strict=True))
    assert not all(torch.allclose(k, o.double(), rtol=0, atol=1e-4) for k, o in zip(kept, online, strict=True))
    with pytest.raises(ConfigError, match="weight_average"):
        P.PPDQNConfig(weight_average=1.0)


def test_bad_config():
    with pytest.raises(ConfigError, match="lagrangian"):
        P.PPDQNConfig(lagrangian="fuzzy")
    with pytest.raises(ConfigError, match="action set must be one of paper, full"):
        P.PPDQNConfig(actions="all")
    with pytest.raises(ConfigError, match="episodes"):
        P.PPDQNConfig(episodes=0)


def test_train_command_writes_a_run(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["train", "--task", "push_pull", "--dataset", str(BUNDLED_DATASET), "--episodes", "1",
                                  "--parallel", "1",
                                  "--eval-seeds", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    result = json.loads((out / "result.json").read_text())
    # the manifest's splits: train seeds 0-2, evaluated on validation seed 10 (test seed 16 is read by no train)
    assert result["disjoint_episodes"] and result["train_episodes"] == [f"push_pull_seed{s}.mcap" for s in range(3)]
    test = ["push_pull_seed10.mcap"]
    assert result["eval_episodes"] == test
    ev = result["evaluation"]["fs_ppdqn"]
    assert ev["runs"] == 1
    assert {r["episode"] for r in ev["per_seed"]} == set(test)
    met = [r["angle_error_increase_pct"] <= 0.002 and r["velocity_error_increase_pct"] <= 0.005 for r in ev["per_seed"]]
    assert ev["constraint_met_fraction"] == sum(met) / 1
    assert len(json.loads((out / "curves.json").read_text())) == 1
    _net, side = P.load_checkpoint(out / "policy.pt", task="push_pull")
    assert side["constraint"]["name"] == "strict" and side["train_channel_seeds"].startswith("10000")
    bad = CliRunner().invoke(main, ["train", "--task", "push_pull", "--constraint", "tight"])
    assert bad.exit_code == 2 and "constraint 'tight' is not" in bad.output


def _short_pick_place(n: int = 400):
    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap")
    return dataclasses.replace(tr, t_ns=tr.t_ns[:n], q=tr.q[:n], dq=tr.dq[:n], tau=None,
                               gripper_width=tr.gripper_width[:n], gripper_closed=tr.gripper_closed[:n],
                               force=tr.force[:n], object_position=tr.object_position[:n], phase=tr.phase[:n])


def test_the_action_set_sizes_the_network_and_keys_the_config():
    assert P.PPDQNConfig().actions == "paper" and P.N_ACTIONS == {"paper": 2, "full": 3, "no_fs": 2}
    assert tuple(P.make_network(P.PPDQNConfig(actions="full"))[-1].weight.shape) == (3, 128)
    assert P.PPDQNConfig(actions="full").as_dict()["actions"] == "full"
    assert P.PPDQNConfig().as_dict()["actions"] == "paper"


def test_tiny_training_with_the_full_action_set_decides_by_codes():
    from gsc_replay.replay import replay  # noqa: PLC0415 - only this test replays

    short = _short_pick_place()
    cfg = P.PPDQNConfig(episodes=2, parallel=2, memory=1000, actions="full", select="last", weight_average=0.0)
    res = P.train([short], R.CONSTRAINTS["strict"], cfg, channel_seeds=iter(range(100, 200)))
    assert len(res.curves) == 2 and res.net[-1].out_features == 3
    # episode 0 explores (epsilon 0.99): about a third of the slots each send nothing, FS's or the full message,
    # so the load lies between FS's and the full message's
    full = short.n_slots * 44
    assert 0.15 * full < res.curves[0]["cumulative_load_bytes"] < 0.85 * full
    pol = P.DQNPolicy(res.net, epsilon=0.5, rng=np.random.default_rng(1))
    out = replay(short, ("wireless", "p"), [0], policies={"p": pol})["variants"]["p"]
    assert pol.last_action is not None and set(pol.last_action.tolist()) <= {0, 1, 2}
    view_codes = []

    class Spy(P.DQNPolicy):
        def decide(self, view, rows):
            d = super().decide(view, rows)
            view_codes.append(d)
            return d
    spy = Spy(res.net, epsilon=0.9, rng=np.random.default_rng(2))
    replay(short, ("wireless", "p"), [0, 1], policies={"p": spy})
    codes = np.concatenate(view_codes)
    assert codes.dtype == np.int8 and set(codes.tolist()) == {0, 1, 2}
    assert 0 <= out["load_reduction_pct"] <= 100
    # the paper's set: decide() gives the send mask, as before
    paper = P.DQNPolicy(P.make_network(P.PPDQNConfig()))
    rows = np.arange(2)
    from gsc_replay.env import ReplayConfig, ReplayEnv, make_rows  # noqa: PLC0415

    env = ReplayEnv(short, make_rows(("p",), [0, 1], {"p": None}), [0, 1], ReplayConfig())
    assert paper.decide(env.reset(), rows).dtype == np.bool_


def test_the_full_action_set_counts_the_bytes_sent_in_the_reward(monkeypatch):
    """With every action 2 (the full message) the learners' load is Wireless's: the reward is -1 a slot."""
    short = _short_pick_place(200)
    monkeypatch.setattr(P.DQNPolicy, "act", lambda self, obs: np.full(len(obs), 2))
    cfg = P.PPDQNConfig(episodes=1, parallel=2, memory=1000, actions="full", select="last")
    rec = P.train([short], R.CONSTRAINTS["strict"], cfg, channel_seeds=iter(range(100, 200))).curves[0]
    assert rec["cumulative_load_bytes"] == 44 * short.n_slots and rec["load_reduction_pct"] == 0.0
    assert rec["angle_increase_pct"] == 0.0 and rec["velocity_increase_pct"] == 0.0  # the Wireless twins' errors


def test_the_no_fs_action_set_sends_the_full_message_for_its_second_action(monkeypatch, tmp_path):
    """Without FS (the ablation) output 1 is the full message: every slot sending makes the load Wireless's,
    in training, in a policy's decisions, in a bank's and after a checkpoint round trip."""
    from gsc_replay.replay import replay  # noqa: PLC0415 - only this test replays

    short = _short_pick_place(200)
    cfg = P.PPDQNConfig(episodes=1, parallel=2, memory=1000, actions="no_fs", select="last")
    with monkeypatch.context() as m:
        m.setattr(P.DQNPolicy, "act", lambda self, obs: np.ones(len(obs), dtype=np.int64))
        rec = P.train([short], R.CONSTRAINTS["strict"], cfg, channel_seeds=iter(range(100, 200))).curves[0]
    assert rec["cumulative_load_bytes"] == 44 * short.n_slots and rec["load_reduction_pct"] == 0.0
    net = P.make_network(cfg)
    with torch.no_grad():  # Q = (0, 1) everywhere: always the second action
        net[4].weight.zero_()
        net[4].bias.copy_(torch.tensor([0.0, 1.0]))
    P.save_checkpoint(tmp_path / "n.pt", net, {"task": "pick_place", "config": cfg.as_dict()})
    back, side = P.load_checkpoint(tmp_path / "n.pt", actions="no_fs")
    assert side["actions"] == "no_fs" and P.DQNPolicy(back).codes.tolist() == [0, 2]
    names = ("wireless", "a", "b")
    for pols in ({"a": P.DQNPolicy(net), "b": P.DQNPolicy(back)},
                 dict(zip(names[1:], P.DQNBank([net, back]).members, strict=True))):
        out = replay(short, names, [0, 1], policies=pols)["variants"]
        for k in ("a", "b"):
            assert out[k]["cumulative_load_bytes"] == out["wireless"]["cumulative_load_bytes"] == 44 * short.n_slots
    with pytest.raises(GscError, match="one action set"):
        P.DQNBank([net, P.make_network(P.PPDQNConfig())])


def test_a_dqn_bank_of_full_action_networks_decides_as_one_policy_per_network():
    from gsc_replay.replay import replay  # noqa: PLC0415 - only this test replays

    tr = _short_pick_place(500)
    nets = [P.make_network(P.PPDQNConfig(actions="full")) for _ in range(2)]
    with torch.no_grad():  # Q = (4 delta^c_{t-1}, 1.1, c x 10 x staleness): drop after a delivery, else FS's
        for k, n in enumerate(nets):  # message, or the full one once the staleness is high enough
            for m in (n[0], n[2], n[4]):
                m.weight.zero_()
                m.bias.zero_()
            n[0].weight[0, 14], n[0].weight[1, 15] = 2.0, 10.0
            n[2].weight[0, 0], n[2].weight[1, 1] = 1.0, 1.0
            n[4].weight[0, 0], n[4].bias[1], n[4].weight[2, 1] = 2.0, 1.1, (2.4, 4.0)[k]
    names = ("wireless", "a", "b")
    bank = P.DQNBank(nets)
    one = replay(tr, names, range(2), policies=dict(zip(names[1:], bank.members, strict=True)))
    apart = replay(tr, names, range(2), policies={k: P.DQNPolicy(n) for k, n in zip(names[1:], nets, strict=True)})
    assert one["variants"] == apart["variants"]
    a, b = one["variants"]["a"], one["variants"]["b"]
    # a: drop, FS's message, and after a loss the full one; b: drop, then the full message
    assert 0 < a["packets_sent"] < 500 and a["cumulative_load_bytes"] < 44 * a["packets_sent"]
    assert b["cumulative_load_bytes"] == 44 * b["packets_sent"]
    with pytest.raises(GscError, match="one architecture"):
        P.DQNBank([nets[0], P.make_network(P.PPDQNConfig())])


def test_checkpoint_round_trips_the_action_set(tmp_path):
    cfg = P.PPDQNConfig(actions="full")
    net = P.make_network(cfg)
    P.save_checkpoint(tmp_path / "p.pt", net, {"task": "pick_place", "config": cfg.as_dict()})
    back, side = P.load_checkpoint(tmp_path / "p.pt", task="pick_place", actions="full")
    x = torch.randn(4, 16)
    assert torch.equal(back(x), net(x)) and side["actions"] == "full" and side["config"]["actions"] == "full"
    assert P.DQNPolicy(back).n_actions == 3
    with pytest.raises(GscError, match="uses the 'full' action set, not 'paper'"):
        P.load_checkpoint(tmp_path / "p.pt", actions="paper")
    # a sidecar without the setting (written before it existed) is the paper's: a 2-output network
    paper = P.make_network(P.PPDQNConfig())
    old = {k: v for k, v in P.PPDQNConfig().as_dict().items() if k != "actions"}
    P.save_checkpoint(tmp_path / "old.pt", paper, {"task": "pick_place", "config": old})
    assert "actions" not in json.loads((tmp_path / "old.pt.json").read_text())["config"]
    back, side = P.load_checkpoint(tmp_path / "old.pt")
    assert side["actions"] == "paper" and back[-1].out_features == 2
    # a sidecar that names the wrong set does not fit the weights; an unknown set is refused by name
    meta = json.loads((tmp_path / "old.pt.json").read_text())
    (tmp_path / "old.pt.json").write_text(json.dumps({**meta, "config": {**meta["config"], "actions": "full"}}))
    with pytest.raises(GscError, match="does not fit its sidecar"):
        P.load_checkpoint(tmp_path / "old.pt")
    (tmp_path / "old.pt.json").write_text(json.dumps({**meta, "config": {**meta["config"], "actions": "most"}}))
    with pytest.raises(GscError, match=r"field config\.actions is 'most'"):
        P.load_checkpoint(tmp_path / "old.pt")
