"""The manifest.json and the README.md of a generated folder: what the C holds, for the runtime and for people.

The manifest gives the generator (CasADi's version and options), the model's dimensions, parameters, joint limits
and bodies, every function's inputs, outputs and work sizes, the layouts of the steps' vectors (LAYOUTS) and the
sha256 of every C file (the C carries a digest of the rest: `<model>_manifest_digest()`); the README says, from the manifest, how to build and call the C and what accuracy to expect.
"""

from __future__ import annotations

import hashlib
import json

import casadi as ca

from spacecl import manifest_schema
from spacecl.codegen import identification, layout, symbolic
from spacecl.codegen.spec import PARAMETER_NAMES, PARAMETER_UNITS
from spacecl.manifest_schema import FORMAT_VERSION

# The vectors of the generated steps (state, parameters, diagnostics), described in the manifest.
LAYOUTS = {"controller_state": layout.CONTROLLER_STATE, "controller_parameters": layout.CONTROLLER_PARAMETERS,
           "controller_diagnostics": layout.CONTROLLER_DIAGNOSTICS,
           "controller_qp_diagnostics": layout.CONTROLLER_QP_DIAGNOSTICS, "estimator_state": layout.ESTIMATOR_STATE,
           "estimator_parameters": layout.ESTIMATOR_PARAMETERS, "estimator_diagnostics": layout.ESTIMATOR_DIAGNOSTICS,
           "concurrent_state": layout.CONCURRENT_STATE, "concurrent_parameters": layout.CONCURRENT_PARAMETERS,
           "concurrent_diagnostics": layout.CONCURRENT_DIAGNOSTICS, "sensor_errors": layout.SENSOR_ERRORS,
           "sensor_parameters": layout.SENSOR_PARAMETERS, "screen_parameters": layout.SCREEN_PARAMETERS,
           "fault_parameters": layout.FAULT_PARAMETERS}


def documents(model: symbolic.SymbolicModel, content: dict, files: dict[str, bytes]) -> dict[str, bytes]:
    """manifest.json and README.md of generated/<model>/ as bytes, keyed by file name: `content` is `content()`'s
    manifest, `files` the C files (the manifest adds their sha256). The manifest is checked against the schema the
    runtime reads it with (spacecl/manifest_schema.py)."""
    manifest = {**content, "files": {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())}}
    manifest_schema.validate(manifest, f"generated/{model.spec.name}/manifest.json")
    return {"manifest.json": (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode(),
            "README.md": _readme(model, manifest).encode()}


def content(model: symbolic.SymbolicModel, source: str, codegen_options: dict) -> dict:
    """The manifest but its "files" (the C carries this part's digests: manifest_schema.digest_text): `source` is
    the model file's label, `codegen_options` CasADi's code-generation options."""
    spec = model.spec
    limits = [b.limits for b in spec.bodies[1:]]
    return {
        "format_version": FORMAT_VERSION,
        "model": spec.name,
        "description": spec.description,
        "source": source,
        "model_hash": spec.model_hash,
        "generator": {"casadi": ca.__version__, "codegen_options": codegen_options,
                      "function_options": symbolic.FUNCTION_OPTIONS},
        "dimensions": {"n": spec.n, "qb": 7, "nu": 6 + spec.n, "h": len(PARAMETER_NAMES)},
        "parameters": {"names": list(PARAMETER_NAMES), "units": list(PARAMETER_UNITS),
                       "h_true": spec.h_true.tolist(), "body": spec.unknown.name,
                       "known_mass": identification.known_mass(spec),
                       "reduced_names": list(identification.REDUCED_PARAMETER_NAMES),
                       "reduced_units": list(identification.REDUCED_PARAMETER_UNITS)},
        "joint_limits": {key: [lim.to_dict()[key] for lim in limits]          # None: unbounded, no limit
                         for key in ("lower", "upper", "rate", "acceleration", "effort")},
        "bodies": spec.to_dict()["bodies"],
        "functions": [_function_entry(doc, fn) for doc, fn in zip(symbolic.FUNCTIONS, model.functions)],
        "layouts": {name: table.describe(layout.dimensions(spec.n)) for name, table in LAYOUTS.items()},
    }


def _function_entry(doc: symbolic.FunctionDoc, fn: ca.Function) -> dict:
    for i in range(fn.n_out()):
        if not fn.sparsity_out(i).is_dense():
            raise RuntimeError(f"{fn.name()}: output {i} is sparse; the runtime and the README promise dense outputs")
    def ports(names, size):
        return [{"name": nm, "shape": list(size(i))} for i, nm in enumerate(names)]
    return {
        "name": fn.name(), "short": doc.name, "summary": doc.summary,
        "inputs": ports(doc.inputs, fn.size_in), "outputs": ports(doc.outputs, fn.size_out),
        "work": {"sz_arg": fn.sz_arg(), "sz_res": fn.sz_res(), "sz_iw": fn.sz_iw(), "sz_w": fn.sz_w()},
        "n_instructions": fn.n_instructions(),
    }


def _readme(model: symbolic.SymbolicModel, manifest: dict) -> str:
    name = model.spec.name
    units = ", ".join(f"`{unit}`" for unit in sorted(n for n in manifest["files"] if n.endswith(".c") and "/" not in n))
    rows = "\n".join(
        f"| `{f['name']}` | {_ports(f['inputs'])} | {_ports(f['outputs'])} | {f['work']['sz_w']} | {f['summary']} |"
        for f in manifest["functions"])
    return _README.format(name=name, units=units, rows=rows, source=manifest["source"],
                          casadi=manifest["generator"]["casadi"], model_hash=manifest["model_hash"],
                          description=manifest["description"], known_mass=manifest["parameters"]["known_mass"])


def _ports(ports: list[dict]) -> str:
    """'qb[7], H[12x12]' from manifest port entries."""
    def shape(rows, cols):
        return f"{rows}" if cols == 1 else f"{rows}x{cols}"
    return ", ".join(f"{p['name']}[{shape(*p['shape'])}]" for p in ports)


# The README of a generated folder: `_readme` fills in the model's name, files, manifest entries and functions.
_README = """# `{name}`: generated C (do not edit)

Generated by `spacecl codegen` from `{source}` with CasADi {casadi}
(model hash `{model_hash}`). {description}.

## Files
- `{name}.h` and the translation units {units}: every function below in double precision, standalone C99.
  A unit holds a public function and the internal (file-local) functions it calls and calls the public functions of
  other units by name, so the units compile apart and in parallel; `{name}.c` holds CasADi's version functions and
  `{name}_model_hash()`.
- `float/`: the same files, functions and signatures in single precision: `casadi_real`
  is `float`, every libm call is its `f` form (`sinf`, `cosf`, `sqrtf`) and every literal a float literal,
  so no double arithmetic is left (CasADi's own `casadi_real` option changes only the typedef).
- `manifest.json`: dimensions, parameter names and units, joint limits, each function's inputs, outputs
  and work sizes, and the sha256 of every file.

Take every `.c` of one variant and its `.h` (`cc -c` each, then link the objects, or `cc ... *.c`); they need nothing
but libm and `memset` (which GCC requires of every target), and allocate no heap memory. Both variants define the
same symbols: link one of them. All internal symbols carry the prefix `{name}_`, so several models link into one
binary.

## Which build, which flags
| core | sources | flags (tested with arm-none-eabi-gcc 12.2, newlib 3.3) |
|---|---|---|
| Cortex-M4F (single-precision FPU) | `float/` | `-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -O2 -ffp-contract=off` |
| Cortex-M7 (double-precision FPU) | `.` or `float/` | `-mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=fpv5-d16 -O2 -ffp-contract=off` |
| host, tests | `.` | `gcc -std=c99 -Wall -Wextra -Werror -pedantic -O2` |

Both variants compile clean with `-std=c99 -Wall -Wextra -Werror -Wdouble-promotion -Wfloat-conversion`;
the float objects reference no `__aeabi_d*` helper and no double libm function. Enable the FPU (CPACR)
before calling them. Sizes, stack and accuracy per function: [docs/embedded.md](../../docs/embedded.md)
(`python benchmarks/bench_embedded.py`); the QEMU harness that checks them is [embedded/](../../embedded/).

## Calling convention (CasADi's)
`int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)`: `arg[i]`
points to input i and `res[i]` to output i, dense and column-major; `arg` and `res` must have `f_SZ_ARG` and
`f_SZ_RES` entries, `w` must hold `f_SZ_W` reals and `iw` `f_SZ_IW` integers (macros in the header); `mem` is
0; the return value is 0. `casadi_int` is `long long int` (8 bytes, what `casadi.external` expects).
`{name}_model_hash()` returns the model hash of the manifest.

Coordinates (the project's docs/conventions.md): `qb = (r0, eta, eps)` with a scalar-first unit quaternion, `nu = (v_b,
w_b, dtheta)` with `v_b` and `w_b` in the inertial frame, `h = [1/m, a_x, a_y, a_z, I_xx, I_xy, I_xz, I_yy,
I_yz, I_zz]` of the last body (CoM offset and inertia in its frame, inertia about its CoM). `hr = [mu, c_x,
c_y, c_z, J_xx, J_xy, J_xz, J_yy, J_yz, J_zz]` (kg, kg m, kg m^2) are the reduced parameters: mu = M_k m/(M_k + m)
with M_k = {known_mass!r} kg the mass of the known bodies, c = mu a, J = I + mu (|a|^2 E -
a a^T). The sensitivities differentiate with respect to the measurement errors `e = (dr0, dphi, dtheta, dv_b,
dw_b, ddtheta)` (12 + 2n): dr0, dv_b, dw_b in the inertial frame, dphi a small base-frame rotation
(q_measured = q (x) (1, dphi/2)).

## Accuracy to expect
Double: the round-off of the operations. sin and cos are not libm's but the portable ones at the top of
the units that call them (FreeBSD msun's kernels, within 1 ulp), so every IEEE-754 double target built with
`-ffp-contract=off` computes the host's bits: the M7 parity tests require equality. Float: normwise relative errors of 1e-7 to 1e-6 per output against the
double evaluation (tests allow 1e-5); the plant steps and forward dynamics, which solve with H, are at the
upper end.

The steps keep their state, gains and diagnostics in flat vectors that `manifest.json` lays out field by field
(`layouts`). `{name}_controller_step` and `{name}_controller_qp_step` take the same inputs and return the same
outputs but for their diagnostics (`controller_qp_diagnostics`: controller_step's fields, then the QP's). The QP
(`qp_step`, and inside `controller_qp_step`) stops when its dual optimality test holds within `rel_tol`
(`qp_rel_tol` of `controller_p`, default 1e-14). In float use 1e-6: 1e-14 is never met in single precision, and
every step then falls back to the pseudoinverse command. In float the QP's command differed from double by up
to 8.6e-3 rad/s^2 on 2,000 recorded closed-loop tasks; on an attitude task the bounds cannot meet (slack > 0,
the dual variables at +-w) by about eps w |Hbmo| (0.5 rad/s^2 measured at w = 1e5).

| function | inputs | outputs | sz_w | computes |
|---|---|---|---|---|
{rows}
"""
