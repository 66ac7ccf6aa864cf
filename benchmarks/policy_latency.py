"""Per-chunk CPU latency of the default HealthConditionedVLA and of the paper-size action head.

Run: ``python benchmarks/policy_latency.py [--threads 1]``. One call predicts one chunk
(8 x 7 actions) per batch element; the table gives the median time per call and per element
(ms / chunk = ms / call / batch).
The paper-size row times the 179M-parameter Pro head alone, fed random synthetic backbone
features of the paper's shapes (24 layers x 512 task tokens / 64 query states, width 896):
a full Qwen2.5-0.5B backbone needs its weights on disk and is not timed here.
"""

import argparse
import statistics
import time
from collections.abc import Callable
from functools import partial

import torch
from tensordict import NonTensorStack, TensorDict

from hvla.keys import CAMERAS, STATE_DIM
from hvla.modules import ActionHeadConfig, BridgeAttentionActionHead, HealthConditionedVLA, HealthVLAConfig

PAPER_TASK_TOKENS = 512


def median_ms(call: Callable[[], object], warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def policy_input(config: HealthVLAConfig, batch: int) -> TensorDict:
    size = config.backbone.image_size
    images = {camera: torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8) for camera in CAMERAS}
    return TensorDict(
        {
            "observation": {"image": images, "state": torch.randn(batch, STATE_DIM), "health": torch.rand(batch, 7)},
            "language_instruction": NonTensorStack(*["pick up the black bowl and place it on the plate"] * batch),
        },
        batch_size=[batch],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls for the default model")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    rows = []
    config = HealthVLAConfig()
    policy = HealthConditionedVLA(config).eval()
    for batch in (1, 32):
        data = policy_input(config, batch)
        ms = median_ms(partial(policy, data), 5, args.repeats)
        rows.append(("default model (full pipeline)", batch, args.repeats, ms))

    paper = ActionHeadConfig.paper()
    head = BridgeAttentionActionHead(paper).eval()
    for batch, repeats in ((1, 5), (32, 1)):
        task = torch.randn(batch, paper.num_blocks, PAPER_TASK_TOKENS, paper.width)
        queries = torch.randn(batch, paper.num_blocks, config.backbone.num_action_queries, paper.width)
        proprio = torch.randn(batch, paper.width)
        ms = median_ms(partial(head, task, queries, proprio), 1, repeats)
        rows.append(("paper-size Pro head (synthetic features)", batch, repeats, ms))
        del task, queries

    policy_params = sum(p.numel() for p in policy.parameters())
    head_params = sum(p.numel() for p in head.parameters())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), CPU, torch.inference_mode")
    print(f"default model: {policy_params:,} parameters; paper-size head: {head_params:,} parameters")
    print("paper-size head: timed alone on random synthetic backbone features (no Qwen2.5-0.5B weights)")
    print()
    print(f"| {'model':<42} | {'batch':>5} | {'calls timed':>11} | {'ms / call':>10} | {'ms / chunk':>10} |")
    print(f"|{'-' * 44}|{'-' * 7}|{'-' * 13}|{'-' * 12}|{'-' * 12}|")
    for name, batch, repeats, ms in rows:
        print(f"| {name:<42} | {batch:>5} | {repeats:>11} | {ms:>10.2f} | {ms / batch:>10.2f} |")


if __name__ == "__main__":
    with torch.inference_mode():
        main()
