"""The imitation loss and one training batch.

The network runs through whole episodes tick by tick, all agents of an episode together, with
its GRU hidden state and the spec's communication (neighbours plus the diagonal), as at test
time. Several episodes form one batch as a single group whose attention mask is block-diagonal,
so agents of different episodes never talk. Gradients flow back through `chunk` ticks (truncated
BPTT); the hidden state carries on, detached, across chunks.

Loss: cross-entropy with the Q-values as logits, so argmax Q is the imitated action, plus a small
Huber term pulling Q of the demonstrated action towards its discounted return under the spec's
rewards where it is known (behaviour-cloning ticks): cross-entropy alone leaves the value's offset
free, and the term keeps Q on the scale DQN fine-tuning expects.
"""

from __future__ import annotations

import collections

import numpy as np
import torch
from torch.nn import functional as F

from dhc_ros.policy.network import DHCNet
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.demos import NO_LABEL, Demo

# Agent-ticks with their own cross-entropy weight (`<name>_weight`) and accuracy column: right
# after a push into another agent, back on a recent cell, where the rollout's policy chose otherwise.
MARKED_TICKS = {
    "blocked": Demo.blocked_mask,
    "returned": Demo.returned_mask,
    "differed": Demo.differed_mask,
}


def block_mask(masks: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal `(N, N)` of per-episode `(n_e, n_e)` masks."""
    total = sum(m.shape[0] for m in masks)
    out = np.zeros((total, total), dtype=bool)
    o = 0
    for m in masks:
        k = m.shape[0]
        out[o : o + k, o : o + k] = m
        o += k
    return out


def marked_ticks(demo: Demo) -> dict[str, np.ndarray]:
    """`MARKED_TICKS` name -> `(T, n)` bool of `demo`."""
    return {k: mask(demo) for k, mask in MARKED_TICKS.items()}


def tick_weights(demo: Demo, config: ImitationConfig, marks: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """`(T, n)` cross-entropy weight of each agent-tick of `demo`: a marked tick its mark's weight,
    the largest where it has several. `marks`: `marked_ticks(demo)` when the caller has it."""
    w = np.ones(demo.labels.shape, dtype=np.float32)
    any_mark = np.zeros(demo.labels.shape, dtype=bool)
    for k, mask in (marks or marked_ticks(demo)).items():
        weight = getattr(config, f"{k}_weight")
        w[mask] = np.where(any_mark[mask], np.maximum(w[mask], weight), weight)
        any_mark |= mask
    return w


def _tick_inputs(demos: list[Demo], active: list[int], t: int, per_demo: list[dict]) -> dict[str, np.ndarray]:
    """Tick `t` of the `active` demos, concatenated over their agents; an episode that ended
    repeats its last tick, unlabelled."""
    parts = collections.defaultdict(list)
    for i in active:
        d = demos[i]
        tt = min(t, d.length - 1)
        live = t < d.length
        parts["obs"].append(d.obs[tt])
        parts["comm"].append(d.comm[tt])
        parts["labels"].append(d.labels[tt] if live else np.full(d.num_agents, NO_LABEL))
        parts["returns"].append(d.returns[tt] if live else np.full(d.num_agents, np.nan, np.float32))
        parts["weights"].append(per_demo[i]["weights"][tt])
        for k in MARKED_TICKS:
            parts[k].append(per_demo[i]["marks"][k][tt])
    out = {k: np.concatenate(v) for k, v in parts.items() if k != "comm"}
    out["comm"] = block_mask(parts["comm"])
    return out


def train_batch(  # noqa: PLR0915 - one batch through time: forward, losses, steps and counts in order
    net: DHCNet, opt: torch.optim.Optimizer, demos: list[Demo], config: ImitationConfig
) -> dict[str, float]:
    """Run `demos` together through time, one optimizer step per chunk (or per batch with
    `config.step_per_batch`). Returns mean metrics and the per-mark counts."""
    per_batch = bool(config.step_per_batch)
    device = next(net.parameters()).device
    per_demo = []
    for d in demos:
        marks = marked_ticks(d)
        per_demo.append({"marks": marks, "weights": tick_weights(d, config, marks)})
    labelled = sum(float(p["weights"][d.labels != NO_LABEL].sum()) for d, p in zip(demos, per_demo, strict=True))
    td_labelled = sum(int(((d.labels != NO_LABEL) & np.isfinite(d.returns)).sum()) for d in demos)
    if per_batch:
        opt.zero_grad(set_to_none=True)
    sizes = [d.num_agents for d in demos]
    hidden = [torch.zeros(n, config.hidden_dim, device=device) for n in sizes]
    longest = max(d.length for d in demos)
    totals = collections.Counter()
    precision = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(config.bf16_autocast))
    for start in range(0, longest, config.chunk):
        active = [i for i, d in enumerate(demos) if d.length > start]
        h = torch.cat([hidden[i] for i in active])
        ce_sum = td_sum = torch.zeros(())
        count = correct = td_count = weight_sum = 0
        for t in range(start, min(start + config.chunk, longest)):
            tick = _tick_inputs(demos, active, t, per_demo)
            x = torch.from_numpy(tick["obs"].astype(np.float32)).to(device)
            with precision:
                q, h = net(x, h, torch.from_numpy(tick["comm"]).to(device))
            # float32 even under autocast: the hidden state carried through the chunk and the losses
            q, h = q.float(), h.float()
            lab = torch.from_numpy(tick["labels"]).to(device)
            ret = torch.from_numpy(tick["returns"]).to(device)
            valid = lab != NO_LABEL
            if not valid.any():
                continue
            qv, lv = q[valid], lab[valid]
            vv = valid.cpu().numpy()
            wv = torch.from_numpy(tick["weights"][vv]).to(device)
            ce_sum = ce_sum + (F.cross_entropy(qv, lv, reduction="none") * wv).sum()
            weight_sum += float(wv.sum())
            hit = (qv.argmax(-1) == lv).cpu().numpy()
            correct += int(hit.sum())
            count += int(valid.sum())
            for k in MARKED_TICKS:
                m = tick[k][vv]
                totals[f"{k}_correct"] += int(hit[m].sum())
                totals[f"{k}_count"] += int(m.sum())
            has_ret = torch.isfinite(ret[valid])
            if has_ret.any():
                q_demo = qv.gather(1, lv[:, None])[:, 0][has_ret]
                td_sum = td_sum + F.smooth_l1_loss(q_demo, ret[valid][has_ret], reduction="sum")
                td_count += int(has_ret.sum())
        if count:
            if per_batch:
                # the batch's means: gradients of its chunks add up to the gradient of one loss
                (ce_sum / max(labelled, 1) + config.td_weight * td_sum / max(td_labelled, 1)).backward()
            else:
                ce = ce_sum / max(weight_sum, 1e-12)  # weight 0 on every tick of a chunk: 0, not NaN
                td = td_sum / max(td_count, 1)
                opt.zero_grad(set_to_none=True)
                (ce + config.td_weight * td).backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                opt.step()
            totals["ce_sum"] += float(ce_sum.detach())
            totals["weight"] += weight_sum
            totals["td_sum"] += float(td_sum.detach())
            totals["td_count"] += td_count
            totals["correct"] += correct
            totals["count"] += count
            totals["steps"] += 1
        h = h.detach()
        o = 0
        for i in active:
            hidden[i] = h[o : o + sizes[i]]
            o += sizes[i]
    if per_batch and totals["count"]:
        torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
        opt.step()
        totals["steps"] = 1
    # over the whole batch, as the per-batch step weighs them: ce the weighted mean, td the mean
    # over the ticks whose return is known
    ce_mean = totals["ce_sum"] / max(totals["weight"], 1e-12)
    td_mean = totals["td_sum"] / max(totals["td_count"], 1)
    return {
        "loss": ce_mean + config.td_weight * td_mean,
        "ce": ce_mean,
        "td": td_mean,
        "accuracy": totals["correct"] / max(totals["count"], 1),
        **{f"{k}_{v}": totals[f"{k}_{v}"] for k in MARKED_TICKS for v in ("correct", "count")},
        "samples": totals["count"],
        "steps": totals["steps"],
    }
