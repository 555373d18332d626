"""Text-encoder throughput: sentences/s of ``language.load_encoder(...).encode`` (tokenize + jitted BERT
forward + host copy), after one warm-up call that compiles the batch shape.

    python -m benchmarks.language_speed [--encoder minilm] [--n 512] [--batch 64] [--repeats 3]

Prints one JSON line (device, encoder, n, batch, best and median seconds, sentences/s from the best).
The texts are instructions/templates with varied fill words, ~6-14 tokens each, padded to 77.
"""
import argparse
import itertools
import json
import statistics
import time

import jax

from anybimanual_jax import language

_WORDS = ("red", "blue", "green", "yellow", "top", "middle", "bottom", "left", "right", "tall")


def make_texts(n: int) -> list[str]:
    """n distinct-ish texts: the 18 skill templates and two bimanual instructions, filled with varied words."""
    templates = [t.template.split(", [")[0] for t in language.SKILL_TEMPLATES]
    templates += ["hand over the {} item", "push the {} and {} button"]
    out = []
    for template, words in zip(itertools.cycle(templates), itertools.cycle(itertools.permutations(_WORDS, 2))):
        if len(out) == n:
            break
        out.append(template.format(*words[: template.count("{}")]))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Text-encoder throughput (sentences/s).")
    parser.add_argument("--encoder", default="minilm", choices=language.encoder_names())
    parser.add_argument("--n", type=int, default=512, help="texts per timed call")
    parser.add_argument("--batch", type=int, default=64, help="texts per jitted forward")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)

    encoder = language.load_encoder(args.encoder, batch_size=args.batch)
    texts = make_texts(args.n)
    start = time.perf_counter()
    encoder.encode(texts)  # compiles the batch shapes used below
    first = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        encoder.encode(texts)
        times.append(time.perf_counter() - start)
    best = min(times)
    print(json.dumps(dict(
        device=str(jax.devices()[0].device_kind), backend=jax.default_backend(), encoder=encoder.encoder_id,
        width=encoder.width, max_len=encoder.max_len, n=args.n, batch=args.batch, first_call_s=round(first, 3),
        best_s=round(best, 3), median_s=round(statistics.median(times), 3),
        sentences_per_s=round(args.n / best, 1))))


if __name__ == "__main__":
    main()
