"""The report of `rcm-jax bench`: the device line, markdown tables of the rows, and the
issue's targets, each checked against the rows measured in the same run."""

from __future__ import annotations

import platform

import jax

from rcm_jax.apps.bench.host import cpu_count


def device_line() -> str:
    """The devices, host and JAX version the rows were measured on, in one line."""
    d = jax.devices()[0]
    return (
        f"{len(jax.devices())} x {d.device_kind} ({jax.default_backend()}), host "
        f"{platform.machine()} with {cpu_count()} CPU cores, JAX {jax.__version__}"
    )


def format_table(rows: list[dict]) -> list[str]:
    """A markdown table of `rows` (the union of their keys, in order of first appearance;
    floats to 4 significant digits, None as '-')."""
    if not rows:
        return []
    keys = list(dict.fromkeys(k for r in rows for k in r))

    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    return [
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
        *("| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows),
    ]


def targets(sections: dict) -> list[str]:
    """The issue's targets, each checked against the rows measured in this run (or 'not
    measured in this run')."""
    out = []
    gpu = jax.default_backend() == "gpu"
    kern = sections.get("kernels", [])
    for kernel in ("rnea", "mass_matrix"):
        for n in sorted({r["batch"] for r in kern}):
            ours = [
                r
                for r in kern
                if r["kernel"] == kernel
                and r["batch"] == n
                and r["impl"].startswith("rcm_jax")
                and r["dtype"] == "float64"
            ]
            refs = [
                r
                for r in kern
                if r["kernel"] == kernel and r["batch"] == n and r["impl"].startswith("Pinocchio")
            ]
            if ours and refs:
                a = max(ours, key=lambda r: r["calls_per_s"])
                b = max(refs, key=lambda r: r["calls_per_s"])
                ratio = a["calls_per_s"] / b["calls_per_s"]
                verdict = "met" if ratio >= 1 else "MISSED"
                line = (
                    f"- {kernel}, batch {n}, float64: {a['impl']} {a['calls_per_s']:.3g}/s vs "
                    f"{b['impl']} ({b['threads']} threads) {b['calls_per_s']:.3g}/s: "
                    f"ratio {ratio:.2f} (target >= 1 on the CPU: {verdict if not gpu else 'n/a'})"
                )
                if a.get("flops_per_call") and a.get("GFLOP_per_s"):
                    line += (
                        f"; XLA counts {a['flops_per_call']:.0f} flops a call, run at "
                        f"{a['GFLOP_per_s']:.2g} GFLOP/s"
                    )
                out.append(line)
    roll = sections.get("rollout", [])
    ref = sections.get("reference", [])
    best_ref = max(ref, key=lambda r: r["env_steps_per_s"]) if ref else None
    for backend, goal in (("mjx", 1e7), ("model", 1e8)):
        big = [r for r in roll if r["backend"] == backend and r["batch"] >= 16384]
        if backend == "model" and big and all(r.get("step") == "reference" for r in big):
            r = max(big, key=lambda r: r["env_steps_per_s"])
            out.append(
                f"- model closed loop at batch >= 16384: the reference step only "
                f"({r['env_steps_per_s']:.3g} env-steps/s at {r['batch']}); the fast path, which "
                f"batched rollouts take and the target is for, not measured in this run"
            )
        elif big:
            r = max(big, key=lambda r: r["env_steps_per_s"])
            line = (
                f"- {backend} closed loop, batch {r['batch']}: {r['env_steps_per_s']:.3g} "
                f"env-steps/s (GPU target {goal:.0e}: "
                f"{'met' if r['env_steps_per_s'] >= goal else 'MISSED'})"
            )
            if best_ref:
                ratio = r["env_steps_per_s"] / best_ref["env_steps_per_s"]
                line += (
                    f"; {ratio:.3g} x the CPU reference ({best_ref['env_steps_per_s']:.3g}/s on "
                    f"{best_ref['threads']} processes; target >= 50: "
                    f"{'met' if ratio >= 50 else 'MISSED'})"
                )
            out.append(line)
        elif roll:
            out.append(f"- {backend} closed loop at batch >= 16384: not measured in this run")
    for g in sections.get("grad", []):
        fwd = [
            r
            for r in roll
            if r["backend"] == g["backend"]
            and r["batch"] == g["batch"]
            and r.get("step", "reference") == g.get("step", "reference")
        ]
        step = f", {g['step']} step" if g.get("step") else ""
        line = (
            f"- gradient, {g['backend']}{step}, batch {g['batch']}, {g['steps']} steps "
            f"(remat {g['remat']}): {g['env_steps_per_s']:.3g} env-steps/s"
        )
        if fwd:
            ratio = g["env_steps_per_s"] / fwd[0]["env_steps_per_s"]
            line += (
                f", {ratio:.3f} x forward (target >= 0.25: {'met' if ratio >= 0.25 else 'MISSED'})"
            )
        if g.get("program_GB") is not None:
            line += f"; XLA buffers {g['program_GB']:.3g} GB"
        if g.get("device_peak_GB") is not None:
            line += f", device peak {g['device_peak_GB']:.3g} GB"
        if g["steps"] >= 10000 and g["batch"] >= 1024:
            mem = g.get("device_peak_GB") or g.get("program_GB")
            if mem is not None:
                line += f" (10 s x 1024 in 16 GB: {'met' if mem <= 16 else 'MISSED'})"
        out.append(line)
    for g in sections.get("memory", []):
        if g.get("program_GB") is not None:
            ok = g["program_GB"] <= 16
            out.append(
                f"- gradient memory, {g['backend']}, batch {g['batch']}, {g['steps']} steps "
                f"(remat {g['remat']}): XLA buffers {g['program_GB']:.3g} GB on "
                f"{jax.default_backend()} (target: 10 s x 1024 in 16 GB: "
                f"{'met' if ok or g['steps'] < 10000 else 'MISSED'})"
            )
    out += _first_result_lines(sections.get("compile", []))
    out += _mjx_impl_lines(sections.get("mjx impl", []))
    out += _fast_path_targets(roll, best_ref, sections.get("step cost", []), gpu)
    steps = sections.get("step cost", [])
    for backend in dict.fromkeys(r["backend"] for r in steps):
        rows = [r for r in steps if r["backend"] == backend]
        if len(rows) >= 2:
            old, new = rows[0], rows[-1]
            parts = []
            for key, what in (("in_scan", "compiled in a scan body"), ("traced", "as traced")):
                f0, f1 = old[f"{key}_flops_per_member"], new[f"{key}_flops_per_member"]
                b0, b1 = old[f"{key}_bytes_per_member"], new[f"{key}_bytes_per_member"]
                if None in (f0, f1, b0, b1):
                    continue
                parts.append(
                    f"{what} {f0:.4g} -> {f1:.4g} flops ({f1 / f0:.2f}x), "
                    f"{b0:.4g} -> {b1:.4g} bytes ({b1 / b0:.2f}x)"
                )
            out.append(
                f"- one control step, {backend}, per member, {old['code']} -> {new['code']}: "
                + "; ".join(parts)
            )
    return out or ["- no targets apply to the parts run"]


def _mjx_impl_lines(rows) -> list[str]:
    """MJX's warp implementation against its JAX one, batch by batch: the `mjx` backend would
    keep warp only if it is faster and its gradient runs."""
    out = []
    for n in dict.fromkeys(r["batch"] for r in rows):
        by = {r["impl"]: r for r in rows if r["batch"] == n}
        jax_row, warp = by.get("jax"), by.get("warp")
        if jax_row is None or warp is None:
            continue
        if "steps_per_s" not in warp or "steps_per_s" not in jax_row:
            why = warp.get("error") or jax_row.get("error")
            out.append(f"- MJX impl warp, batch {n}: not measured ({why})")
            continue
        ratio = warp["steps_per_s"] / jax_row["steps_per_s"]
        keep = ratio > 1 and warp.get("grad") == "ok"
        out.append(
            f"- MJX impl warp, batch {n}: {warp['steps_per_s']:.3g} steps/s, {ratio:.3g} x "
            f"impl jax ({jax_row['steps_per_s']:.3g}); qpos within {warp['max_dq_vs_jax']:.2g} "
            f"rad of jax's, within {warp['max_dq_vs_mujoco_c']:.2g} rad of MuJoCo C (jax: "
            f"{jax_row['max_dq_vs_mujoco_c']:.2g}); gradient: {warp.get('grad')}; the mjx backend "
            f"{'could take it' if keep else 'keeps impl jax'}"
        )
    return out


# The closed loop's first-result target of the benchmark issue: 5 s where the code it started
# from (this revision) took 10.2 s on the issue's host, i.e. >= 10.2 / 5 = 2.04x faster side by
# side on another host.
FIRST_RESULT_ISSUE = ("a1fa933", 10.2, 5.0)


def _first_result_lines(rows: list[dict]) -> list[str]:
    """The compile part's verdicts: this checkout's first results against their targets (5 s
    for the closed loop, 30 s for the kinematic rollout), and a baseline's closed loop beside
    this checkout's as the ratio of the medians (against the issue's 2.04x where the baseline is
    the revision the issue measured)."""
    ours = {r["rollout"]: r for r in rows if r.get("code", "this checkout") == "this checkout"}
    out = []
    for c in ours.values():
        goal = 5.0 if "closed-loop" in c["rollout"] else 30.0
        line = (
            f"- time to first result, {c['rollout']}: {c['first_result_s']:.3g} s "
            f"(CPU target <= {goal:g} s: {'met' if c['first_result_s'] <= goal else 'MISSED'})"
        )
        if c.get("runs", 1) > 1:
            line += (
                f"; median of {c['runs']} fresh interpreters, {c['min_s']:.3g}-{c['max_s']:.3g} s"
            )
        out.append(line)
    for b in rows:
        mine = ours.get(b["rollout"])
        if b.get("code", "this checkout") == "this checkout" or mine is None:
            continue
        ratio = b["first_result_s"] / mine["first_result_s"]
        line = (
            f"- time to first result, {b['rollout']}, this checkout beside {b['code']} "
            f"(medians of {b.get('runs', 1)} alternating fresh interpreters each): "
            f"{mine['first_result_s']:.3g} s against {b['first_result_s']:.3g} s, {ratio:.2f} x"
        )
        rev, then, goal = FIRST_RESULT_ISSUE
        if rev in b["code"]:
            need = then / goal
            line += (
                f" (the target, {goal:g} s where {rev} took {then:g} s on the issue's host, "
                f"asks >= {need:.2f} x: {'met' if ratio >= need else 'MISSED'})"
            )
        out.append(line)
    return out


LOG_EVERY = 10  # the bench members log every 10th step (`thesis_members`)


def _fast_path_targets(roll, best_ref, steps, gpu) -> list[str]:
    """The targets of the fast path (issue 18): the model closed loop against the MuJoCo C +
    NumPy reference and the reference step, its compile time, and XLA's flops and bytes per
    member-step."""
    out = []
    for r in roll:
        if r["backend"] != "model" or not r.get("step", "").startswith("fast"):
            continue
        line = f"- model closed loop, fast step, batch {r['batch']}: {r['env_steps_per_s']:.3g}/s"
        same = [
            x
            for x in roll
            if x["backend"] == "model" and x["batch"] == r["batch"] and x.get("step") == "reference"
        ]
        if same:
            line += (
                f", {r['env_steps_per_s'] / same[0]['env_steps_per_s']:.2f} x the reference step"
            )
        if best_ref and not gpu:
            ratio = r["env_steps_per_s"] / best_ref["env_steps_per_s"]
            line += (
                f", {ratio:.2f} x the MuJoCo C + NumPy reference ({best_ref['env_steps_per_s']:.3g}"
                f"/s, {best_ref['threads']} processes; CPU target >= 2 at 1024: "
                f"{'met' if ratio >= 2 else 'MISSED'})"
            )
        if gpu:  # the compile target is the CPU's (issue 18: the 1024-member closed loop)
            line += f"; compile {r['compile_s']:.3g} s (the 15 s target is the CPU's: n/a)"
        else:
            line += (
                f"; compile {r['compile_s']:.3g} s (target <= 15 s: "
                f"{'met' if r['compile_s'] <= 15 else 'MISSED'})"
            )
        out.append(line)
    ref_rows = [r for r in steps if r["backend"] == "model"]
    for r in steps:
        if not r["backend"].startswith("model, fast") or r.get("unlogged_bytes_per_member") is None:
            continue
        flops = r["in_scan_flops_per_member"] + (LOG_EVERY - 1) * r["unlogged_flops_per_member"]
        flops /= LOG_EVERY
        nbytes = r["in_scan_bytes_per_member"] + (LOG_EVERY - 1) * r["unlogged_bytes_per_member"]
        nbytes /= LOG_EVERY
        goal = 3.4e4 if gpu else 4e4
        line = (
            f"- XLA's count per member-step of the fast step ({'GPU' if gpu else 'CPU'} compile, "
            f"1 logged + {LOG_EVERY - 1} unlogged steps): {flops:.4g} flops, {nbytes:.4g} bytes "
            f"(target <= {goal:.2g} bytes: {'met' if nbytes <= goal else 'MISSED'})"
        )
        if ref_rows and ref_rows[-1].get("unlogged_bytes_per_member") is not None:
            x = ref_rows[-1]
            f0 = x["in_scan_flops_per_member"] + (LOG_EVERY - 1) * x["unlogged_flops_per_member"]
            b0 = x["in_scan_bytes_per_member"] + (LOG_EVERY - 1) * x["unlogged_bytes_per_member"]
            line += (
                f"; the reference step: {f0 / LOG_EVERY:.4g} flops, {b0 / LOG_EVERY:.4g} bytes "
                f"(flops target: not above it: "
                f"{'met' if flops <= f0 / LOG_EVERY else 'MISSED'})"
            )
        out.append(line)
    return out
