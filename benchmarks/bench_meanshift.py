"""Milliseconds per 640x480 frame of the NumPy cosine mean shift at UCN's settings, one core.

Builds a synthetic embedding image like UCN's network output (64 channels at the input
resolution): a background and ``--objects`` elliptic objects, each with its own unit prototype,
per-pixel noise of about 0.01 in 0.5 * (1 - cos), and embeddings blended across a 3-pixel band
at every object boundary. It then times
:func:`rf_annotate_core.segmentation.meanshift.cluster_embeddings` at the default
:class:`~rf_annotate_core.segmentation.meanshift.MeanShiftConfig` (kappa 20, 100 seeds,
10 iterations, epsilon 0.04) and checks that the objects come out as instances. For comparison
it also times assigning every pixel (``assign_row_step=1``) in the same run and counts the
pixels whose label differs.

Usage: ``.venv/bin/python benchmarks/bench_meanshift.py [--repeats 20] [--threads 1]``.
The target is at most 30 ms per frame on one core.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from rf_annotate_core.segmentation.meanshift import MeanShiftConfig

TARGET_MS = 30.0


def _limit_threads(threads: int) -> None:
    """Pin the BLAS thread pools (must run before NumPy is imported)."""
    for var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS',
                'BLIS_NUM_THREADS', 'VECLIB_MAXIMUM_THREADS'):
        os.environ[var] = str(threads)


def build_embeddings(height: int, width: int, channels: int, objects: int, *, seed: int = 0,
                     ) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """(C, H, W) float32 unit embeddings and the (H, W) int32 object ids (0 = background)."""
    import numpy as np
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    ids = np.zeros((height, width), dtype=np.int32)
    v, u = np.mgrid[0:height, 0:width]
    for k in range(1, objects + 1):
        cv, cu = rng.uniform(0.15, 0.85) * height, rng.uniform(0.1, 0.9) * width
        av, au = rng.uniform(0.04, 0.12) * height, rng.uniform(0.03, 0.1) * width
        ids[((v - cv) / av) ** 2 + ((u - cu) / au) ** 2 <= 1.0] = k
    protos = rng.normal(size=(objects + 1, channels)).astype(np.float32)
    protos /= np.linalg.norm(protos, axis=1, keepdims=True)
    emb = protos[ids].transpose(2, 0, 1)
    emb = ndimage.uniform_filter(emb, size=(1, 3, 3), mode='nearest')
    emb += rng.normal(scale=0.02, size=emb.shape).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=0, keepdims=True)
    return np.ascontiguousarray(emb, dtype=np.float32), ids


def _recovered(labels: NDArray[np.int32], ids: NDArray[np.int32]) -> int:
    """Objects whose pixels are at least 95 % one instance that is at least 95 % that object."""
    import numpy as np

    lab = labels.ravel()
    gt = ids.ravel()
    joint = np.zeros((int(gt.max()) + 1, int(lab.max()) + 1), dtype=np.int64)
    np.add.at(joint, (gt, lab), 1)
    good = 0
    for k in range(1, joint.shape[0]):
        best = int(np.argmax(joint[k]))
        purity = joint[k, best] / max(1, joint[:, best].sum())
        good += bool(best != 0 and joint[k, best] >= 0.95 * joint[k].sum() and purity >= 0.95)
    return good


def main() -> None:
    """Run the benchmark and print the figure."""
    cli = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cli.add_argument('--repeats', type=int, default=20, help='timed frames (default 20)')
    cli.add_argument('--threads', type=int, default=1, help='BLAS threads (default 1)')
    cli.add_argument('--channels', type=int, default=64, help='embedding size (UCN: 64)')
    cli.add_argument('--objects', default='5,10',
                     help='objects per frame, comma-separated cases (default 5,10)')
    cli.add_argument('--width', type=int, default=640)
    cli.add_argument('--height', type=int, default=480)
    args = cli.parse_args()
    _limit_threads(args.threads)
    from rf_annotate_core.segmentation.meanshift import MeanShiftConfig

    config = MeanShiftConfig()
    print(f'{args.width}x{args.height}, {args.channels} channels, {args.threads} thread(s); '
          f'{config}')
    failed = False
    for objects in (int(n) for n in args.objects.split(',')):
        failed |= not _run_case(args, objects, config)
    if failed:
        sys.exit('the objects were not all recovered')


def _run_case(args: argparse.Namespace, objects: int, config: MeanShiftConfig) -> bool:
    """Time one case and print its lines; False when an object was not recovered."""
    import dataclasses

    import numpy as np

    from rf_annotate_core.segmentation.meanshift import cluster_embeddings

    emb, ids = build_embeddings(args.height, args.width, args.channels, objects)
    every_row = dataclasses.replace(config, assign_row_step=1)
    labels = cluster_embeddings(emb, config=config)
    exact = cluster_embeddings(emb, config=every_row)
    times: dict[str, list[float]] = {'default': [], 'every row': []}
    cpu = []
    for _ in range(args.repeats):  # interleaved, so both see the same machine
        t0, c0 = time.perf_counter(), time.process_time()
        cluster_embeddings(emb, config=config)
        times['default'].append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        cluster_embeddings(emb, config=every_row)
        times['every row'].append(time.perf_counter() - t0)
    ms = 1e3 * float(np.median(times['default']))
    exact_ms = 1e3 * float(np.median(times['every row']))
    found = _recovered(labels, ids)
    verdict = 'ok' if ms <= TARGET_MS else 'ABOVE TARGET'
    print(f'{objects:3d} objects: {ms:6.1f} ms per frame (median of {args.repeats}, min '
          f'{1e3 * min(times["default"]):.1f} ms, CPU {1e3 * float(np.median(cpu)):.1f} ms); '
          f'{int(labels.max())} instances, {found}/{objects} objects recovered  '
          f'[target <= {TARGET_MS:.0f} ms: {verdict}]')
    print(f'             every row assigned: {exact_ms:6.1f} ms ({exact_ms / ms:.2f}x); '
          f'{int(np.count_nonzero(labels != exact))} of {labels.size} pixels labelled '
          f'differently')
    return found == objects


if __name__ == '__main__':
    main()
