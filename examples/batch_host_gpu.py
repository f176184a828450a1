"""Run the host itself (VGGT-Long with the SGIA plugin) per sequence as Ray GPU tasks.

Each task takes one GPU (``num_gpus=1``), builds the real host's ``VGGT_Long`` from its own
checkout and config, installs SGIA with the two lines of docs/hosts.md, runs it and returns
where ``camera_poses.txt`` went; the chunk cache it leaves (``_tmp_results_unaligned``, keep
``delete_temp_files: False``) can then go into a ``vggt-align batch`` manifest for the
host/SGIA comparison on CPUs.  A failing sequence is reported and the others go on.

    # on the cluster's head node (every node: the host's checkout and environment, this package)
    ray start --head
    python examples/batch_host_gpu.py --vggt-long /opt/VGGT-Long --config /opt/VGGT-Long/configs/base_config.yaml \\
        --address auto --out runs  seq07=/data/kitti/07/image_2 seq00=/data/kitti/00/image_2
"""

from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path


def run_host_sequence(vggt_long_dir: str, config_path: str, image_dir: str, save_dir: str,
                      camera_height: float | None) -> dict:
    """One sequence through the real VGGT-Long with SGIA (runs on the GPU of its Ray task)."""
    try:
        sys.path.insert(0, vggt_long_dir)                  # the host's checkout, unedited
        import yaml
        from vggt_long import VGGT_Long  # noqa: E402 - the host's module

        import sgia_plugin

        config = yaml.safe_load(Path(config_path).read_text())
        config["Model"]["delete_temp_files"] = False      # keep the chunk cache for realign / batch
        host = VGGT_Long(image_dir, save_dir, config)
        sgia = sgia_plugin.install(host, camera_height=camera_height)
        host.run()
        host.close()
        sgia.uninstall()
        return {"image_dir": image_dir, "status": "ok", "poses": str(Path(save_dir) / "camera_poses.txt"),
                "chunks": str(Path(save_dir) / "_tmp_results_unaligned")}
    except Exception as exc:  # noqa: BLE001 - one failing sequence must not stop the others
        return {"image_dir": image_dir, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=5)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sequences", nargs="+", help="NAME=IMAGE_DIR, one per sequence")
    ap.add_argument("--vggt-long", required=True, help="the host's checkout (DengKaiCQ/VGGT-Long)")
    ap.add_argument("--config", required=True, help="the host's config YAML")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--address", default=None, help="Ray cluster address ('auto' on a node of a started cluster)")
    ap.add_argument("--camera-height", type=float, default=1.65)
    args = ap.parse_args(argv)
    pairs = []
    for item in args.sequences:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            ap.error(f"sequence {item!r}: expected NAME=IMAGE_DIR")
        pairs.append((name, path))
    import ray

    ray.init(address=args.address, include_dashboard=False)
    task = ray.remote(num_gpus=1, max_retries=0)(run_host_sequence)
    refs = {task.remote(args.vggt_long, args.config, path, str(args.out / name), args.camera_height): name
            for name, path in pairs}
    failed = 0
    for ref, name in refs.items():
        res = ray.get(ref)
        print(f"{name}: {res['status']} {res.get('poses') or res.get('error')}")
        failed += res["status"] != "ok"
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
