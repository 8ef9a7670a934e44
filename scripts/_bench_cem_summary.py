"""The masked vs unmasked summary of a ``scripts/bench_cem.py`` run: per network size of the
paper, the plan times with |Z| before and after masking, their ratio against the FLOP ratio,
the iterations that fit the real-time budgets, and mbrl-lib's times beside ours.
"""

from __future__ import annotations

# Masked / unmasked pairs of the paper: the same networks, |Z| before and after masking.
PAIRS = {"highway nets": ("sim50", "sim8"), "stretch-reach nets": ("exp30", "exp6")}


def summary(results):
    """Masked vs unmasked per network size: plan times, ratios, iterations per budget, mbrl-lib."""
    out = {}
    for label, (un, ma) in PAIRS.items():
        if un not in results["settings"] or ma not in results["settings"]:
            continue
        ru, rm = results["settings"][un], results["settings"][ma]
        row = {"unmasked": un, "masked": ma, "ideal_ratio_nominal_flops": ru["nominal_gflop"] / rm["nominal_gflop"]}
        if "computed_gflop" in ru and "computed_gflop" in rm:
            row["ideal_ratio_computed_flops"] = ru["computed_gflop"] / rm["computed_gflop"]
        for key in ("default", "best", "best_split"):
            vu = "default" if key == "default" else ru.get(f"{key}_variant")
            vm = "default" if key == "default" else rm.get(f"{key}_variant")
            if vu is None or vm is None:
                continue
            if "median_s" in ru["jax"].get(vu, {}) and "median_s" in rm["jax"].get(vm, {}):
                tu, tm = ru["jax"][vu]["median_s"], rm["jax"][vm]["median_s"]
                row[key] = {"variants": [vu, vm], "unmasked_s": tu, "masked_s": tm, "ratio": tu / tm}
        row["iterations"] = {s: r.get("realtime_iterations", {}) for s, r in ((un, ru), (ma, rm))}
        if "realtime_iterations_split" in ru and "realtime_iterations_split" in rm:
            row["iterations_split"] = {s: r["realtime_iterations_split"] for s, r in ((un, ru), (ma, rm))}
        if "median_s" in ru.get("mbrl", {}) and "median_s" in rm.get("mbrl", {}):
            row["mbrl"] = {"unmasked_s": ru["mbrl"]["median_s"], "masked_s": rm["mbrl"]["median_s"],
                           "ratio": ru["mbrl"]["median_s"] / rm["mbrl"]["median_s"], "threads": ru["mbrl"]["threads"],
                           "mbrl_over_ours_best": [ru["ratio_mbrl_over_jax_best"], rm["ratio_mbrl_over_jax_best"]]}
            if "ratio_mbrl_over_jax_best_split" in ru and "ratio_mbrl_over_jax_best_split" in rm:
                row["mbrl"]["mbrl_over_ours_best_split"] = [ru["ratio_mbrl_over_jax_best_split"],
                                                            rm["ratio_mbrl_over_jax_best_split"]]
        out[label] = row
    return out


def print_summary(summ):
    """:func:`summary`'s rows as lines on stdout."""
    for label, row in summ.items():
        print(f"{label}: |Z| {row['unmasked']} vs {row['masked']}  ideal ratio {row['ideal_ratio_nominal_flops']:.2f} "
              f"(nominal FLOPs) / {row.get('ideal_ratio_computed_flops', float('nan')):.2f} (FLOPs computed)")
        for key in ("default", "best", "best_split"):
            if key in row:
                r = row[key]
                print(f"  {key:7s} ({r['variants'][0]} / {r['variants'][1]}): unmasked {r['unmasked_s'] * 1e3:.1f} ms, "
                      f"masked {r['masked_s'] * 1e3:.1f} ms, unmasked / masked {r['ratio']:.2f}")
        for s, it in [*row["iterations"].items(), *row.get("iterations_split", {}).items()]:
            print("  " + s + " iterations (" + str(it.get("variant")) + f", budgets x {it.get('budget_scale', 1.0)}): " +
                  ", ".join(f"{b} s: {v['iterations']}" for b, v in it.items() if isinstance(v, dict)))
        if "mbrl" in row:
            m = row["mbrl"]
            print(f"  mbrl-lib ({m['threads']} torch threads): unmasked {m['unmasked_s'] * 1e3:.1f} ms, "
                  f"masked {m['masked_s'] * 1e3:.1f} ms, unmasked / masked {m['ratio']:.2f}; mbrl-lib / ours (best) "
                  f"{m['mbrl_over_ours_best'][0]:.2f}x, {m['mbrl_over_ours_best'][1]:.2f}x"
                  + (f"; over ours split (best) {m['mbrl_over_ours_best_split'][0]:.2f}x, "
                     f"{m['mbrl_over_ours_best_split'][1]:.2f}x" if "mbrl_over_ours_best_split" in m else ""))
