"""State-dict conversion between parta2 and OpenPCDet's Part-A2 models (both ways, strict).

OpenPCDet's ``PartA2.yaml`` (``PartA2Net``) and ``PartA2_free.yaml`` (``PointRCNN``) are
parta2 models built from ``configs/openpcdet_parta2_kitti.yaml`` /
``configs/openpcdet_parta2_free_kitti.yaml``; only the names and a few layouts differ:

==========================================  ============================================
parta2                                      OpenPCDet
==========================================  ============================================
``backbone.conv_input.{conv,bn}``           ``backbone_3d.conv_input.{0,1}``
``backbone.conv1.{conv,bn}``                ``backbone_3d.conv1.0.{0,1}``
``backbone.conv{2,3,4}.i.{conv,bn}``        ``backbone_3d.conv{2,3,4}.i.{0,1}``
``backbone.up{k}.trans.conv{1,2}.{conv,bn}`` ``backbone_3d.conv_up_t{k}.{conv,bn}{1,2}``
``backbone.up{k}.merge.{conv,bn}``          ``backbone_3d.conv_up_m{k}.{0,1}``
``backbone.up{4,3,2}.up.{conv,bn}``         ``backbone_3d.inv_conv{4,3,2}.{0,1}``
``backbone.up1.up.{conv,bn}``               ``backbone_3d.conv5.0.{0,1}``
``bev.conv_out.{conv,bn}``                  ``backbone_3d.conv_out.{0,1}``
``rpn.*``                                   ``backbone_2d.*``
``anchor_head.conv_{cls,box,dir}``          ``dense_head.conv_{cls,box,dir_cls}``
``point_head.{seg,part}.*``                 ``point_head.{cls_layers,part_reg_layers}.*``
``free_head.box.*``                         ``point_head.box_layers.*``
``roi_head.aggregation.{part,sem}.i.*``     ``roi_head.{conv_part,conv_rpn}.i.{0,1}``
``roi_head.shared_fc.*``                    ``roi_head.shared_fc_layer.*``
``roi_head.{score,box}_fc.*``               ``roi_head.{cls,reg}_layers.*``
``roi_head.{score,box}_out``                ``roi_head.{cls,reg}_layers.<last>``
==========================================  ============================================

Layouts: sparse conv weights are ``(Cout, k, k, k, Cin)`` in both; OpenPCDet's RoI-head
FCs are ``Conv1d`` ``(out, in, 1)``, parta2's ``Linear`` ``(out, in)``. The first shared FC
reads the flattened ``(C, 12, 12, 12)`` RoI volume, channel-major; OpenPCDet concatenates
``[conv_rpn, conv_part]``, parta2 ``[part, sem]``, so its columns are swapped block-wise.
parta2 stores that layer cell-major, ``(cells, C, out)`` (:class:`parta2.sparse.SparseFlattenLinear`,
computed on the occupied cells), converted to and from the dense ``(out, C * cells)``.
``global_step`` (OpenPCDet's training counter) is dropped on the way in, 0 on the way out.

Both directions are strict: every key of the target is filled from exactly one source key
of the right shape, and a source key left unused is an error; the message lists each
mismatch.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import torch
from torch import Tensor

from parta2.sparse import weight_from_dense, weight_to_dense

__all__ = ["OpenPCDetKeyError", "to_openpcdet_key", "from_openpcdet", "to_openpcdet",
           "OPENPCDET_EXTRA_KEYS"]

#: OpenPCDet state-dict entries with no parta2 counterpart.
OPENPCDET_EXTRA_KEYS = ("global_step",)
#: the first shared FC of stage II, the one with a layout of its own.
FIRST_FC = "roi_head.shared_fc.0.weight"

_BN_OR_CONV = {"conv": "0", "bn": "1"}

# (parta2 pattern, OpenPCDet replacement); the first match wins. ``{cb}`` in a replacement is
# the conv/bn index of the group named ``cb``.
_RULES: list[tuple[str, str]] = [
    (r"backbone\.conv_input\.(?P<cb>conv|bn)\.(?P<p>.+)", "backbone_3d.conv_input.{cb}.{p}"),
    (r"backbone\.conv1\.(?P<cb>conv|bn)\.(?P<p>.+)", "backbone_3d.conv1.0.{cb}.{p}"),
    (r"backbone\.conv(?P<n>[234])\.(?P<i>\d+)\.(?P<cb>conv|bn)\.(?P<p>.+)",
     "backbone_3d.conv{n}.{i}.{cb}.{p}"),
    (r"backbone\.up(?P<n>\d)\.trans\.conv(?P<j>[12])\.(?P<t>conv|bn)\.(?P<p>.+)",
     "backbone_3d.conv_up_t{n}.{t}{j}.{p}"),
    (r"backbone\.up(?P<n>\d)\.merge\.(?P<cb>conv|bn)\.(?P<p>.+)", "backbone_3d.conv_up_m{n}.{cb}.{p}"),
    (r"backbone\.up1\.up\.(?P<cb>conv|bn)\.(?P<p>.+)", "backbone_3d.conv5.0.{cb}.{p}"),
    (r"backbone\.up(?P<n>[234])\.up\.(?P<cb>conv|bn)\.(?P<p>.+)", "backbone_3d.inv_conv{n}.{cb}.{p}"),
    (r"bev\.conv_out\.(?P<cb>conv|bn)\.(?P<p>.+)", "backbone_3d.conv_out.{cb}.{p}"),
    (r"rpn\.(?P<p>.+)", "backbone_2d.{p}"),
    (r"anchor_head\.conv_cls\.(?P<p>.+)", "dense_head.conv_cls.{p}"),
    (r"anchor_head\.conv_box\.(?P<p>.+)", "dense_head.conv_box.{p}"),
    (r"anchor_head\.conv_dir\.(?P<p>.+)", "dense_head.conv_dir_cls.{p}"),
    (r"point_head\.seg\.(?P<p>.+)", "point_head.cls_layers.{p}"),
    (r"point_head\.part\.(?P<p>.+)", "point_head.part_reg_layers.{p}"),
    (r"free_head\.box\.(?P<p>.+)", "point_head.box_layers.{p}"),
    (r"roi_head\.aggregation\.part\.(?P<i>\d+)\.(?P<cb>conv|bn)\.(?P<p>.+)",
     "roi_head.conv_part.{i}.{cb}.{p}"),
    (r"roi_head\.aggregation\.sem\.(?P<i>\d+)\.(?P<cb>conv|bn)\.(?P<p>.+)",
     "roi_head.conv_rpn.{i}.{cb}.{p}"),
    (r"roi_head\.shared_fc\.(?P<p>.+)", "roi_head.shared_fc_layer.{p}"),
    (r"roi_head\.score_fc\.(?P<p>.+)", "roi_head.cls_layers.{p}"),
    (r"roi_head\.box_fc\.(?P<p>.+)", "roi_head.reg_layers.{p}"),
    (r"roi_head\.score_out\.(?P<p>.+)", "roi_head.cls_layers.{last}.{p}"),
    (r"roi_head\.box_out\.(?P<p>.+)", "roi_head.reg_layers.{last}.{p}"),
]
_COMPILED = [(re.compile(p), r) for p, r in _RULES]


class OpenPCDetKeyError(ValueError):
    """The two state dicts do not correspond; the message lists every mismatch."""


def _fc_last_index(keys: list[str], branch: str) -> int:
    """Index of the output layer of parta2's ``roi_head.<branch>`` stack in OpenPCDet's
    ``make_fc_layers`` Sequential: the hidden layers keep their indices (Linear, BN, ReLU,
    a Dropout after the first) and the output layer follows the last ReLU."""
    idx = [int(m.group(1)) for k in keys if (m := re.match(rf"roi_head\.{branch}\.(\d+)\.", k))]
    return max(idx) + 2 if idx else 0  # last BN, its ReLU, then the output


def to_openpcdet_key(key: str, parta2_keys: list[str] | None = None) -> str:
    """The OpenPCDet name of parta2 state-dict ``key`` (KeyError if it has none).

    ``parta2_keys`` (the whole state dict's keys) places the RoI head's output layers; without
    it the OpenPCDet config's 2-layer branches (``cls_layers.7``) are assumed.
    """
    for pattern, repl in _COMPILED:
        m = pattern.fullmatch(key)
        if m is None:
            continue
        groups = dict(m.groupdict())
        if "cb" in groups:
            groups["cb"] = _BN_OR_CONV[groups["cb"]]
        if "{last}" in repl:
            branch = "score_fc" if key.startswith("roi_head.score_out") else "box_fc"
            groups["last"] = str(_fc_last_index(parta2_keys, branch) if parta2_keys else 7)
        return repl.format(**groups)
    raise KeyError(f"no OpenPCDet name for parta2 key {key!r}")


def _is_fc_weight(opc_key: str) -> bool:
    return bool(re.match(r"roi_head\.(shared_fc_layer|cls_layers|reg_layers)\.\d+\.weight$", opc_key))


def _swap_blocks(w: Tensor, first: int, cells: int) -> Tensor:
    """Columns ``[A | B]`` with A the first ``first`` channels (``first * cells`` columns)
    -> ``[B | A]``."""
    cut = first * cells
    return torch.cat([w[:, cut:], w[:, :cut]], dim=1)


def _first_fc_layout(parta2_sd: Mapping[str, Tensor], source_is_parta2: bool) -> tuple[int, int] | None:
    """(channels of the block that comes first in the source, cells per channel) of the first
    shared FC's columns, or None when the RoI head is not the two-branch sparse-conv one."""
    def width(branch: str) -> int | None:
        keys = sorted((k for k in parta2_sd
                       if re.fullmatch(rf"roi_head\.aggregation\.{branch}\.\d+\.conv\.weight", k)),
                      key=lambda k: int(k.split(".")[3]))
        return int(parta2_sd[keys[-1]].shape[0]) if keys else None

    c_part, c_sem = width("part"), width("sem")
    w = parta2_sd.get(FIRST_FC)
    if c_part is None or c_sem is None or w is None:
        return None
    if w.dim() == 3:  # parta2.sparse.SparseFlattenLinear: (cells, C, F)
        if w.shape[1] != c_part + c_sem:
            return None
        cells = int(w.shape[0])
    elif w.shape[-1] % (c_part + c_sem):
        return None
    else:
        cells = int(w.shape[-1]) // (c_part + c_sem)
    # parta2 columns: [part | sem]; OpenPCDet: [rpn (= sem) | part]
    return (c_part, cells) if source_is_parta2 else (c_sem, cells)


def _mismatch_message(direction: str, missing: list[str], unused: list[str],
                      shapes: list[str]) -> str:
    lines = [f"{direction}: the state dicts do not correspond"]
    for title, items in (("missing in the source", missing), ("left unused", unused),
                         ("shape mismatch", shapes)):
        if items:
            shown = ", ".join(items[:20]) + (f", ... ({len(items)} in all)" if len(items) > 20 else "")
            lines.append(f"  {title}: {shown}")
    return "\n".join(lines)


def from_openpcdet(opc: Mapping[str, Tensor], template: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """OpenPCDet state dict -> parta2 state dict with the keys and shapes of ``template``
    (a parta2 model's ``state_dict()``).

    Raises:
        OpenPCDetKeyError: a template key has no source, a source key is left over
            (besides ``global_step``), or a shape differs.
    """
    keys = list(template)
    out: dict[str, Tensor] = {}
    missing, shapes, used = [], [], set()
    layout = _first_fc_layout(template, False)
    for key in keys:
        name = to_openpcdet_key(key, keys)
        if name not in opc:
            missing.append(f"{key} (OpenPCDet {name})")
            continue
        used.add(name)
        v = opc[name]
        if _is_fc_weight(name) and v.dim() == 3 and v.shape[-1] == 1:
            v = v[..., 0]
        if key == FIRST_FC and v.dim() == 2:
            if layout is not None:
                v = _swap_blocks(v, *layout)
            cell_major = template[key]
            if cell_major.dim() == 3 and v.shape[1] % cell_major.shape[0] == 0:  # dense flattening
                v = weight_from_dense(v, int(cell_major.shape[0]))  # (else the shape check names it)
        want = tuple(template[key].shape)
        if tuple(v.shape) != want:
            shapes.append(f"{name} {tuple(opc[name].shape)} -> {key} {want}")
            continue
        out[key] = v.to(template[key].dtype).clone()
    unused = [k for k in opc if k not in used and k not in OPENPCDET_EXTRA_KEYS]
    if missing or unused or shapes:
        raise OpenPCDetKeyError(_mismatch_message("OpenPCDet -> parta2", missing, unused, shapes))
    return out


def to_openpcdet(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """parta2 state dict (of an OpenPCDet-preset model) -> OpenPCDet state dict, in OpenPCDet's
    layouts (``Conv1d`` FCs, ``[conv_rpn | conv_part]`` columns), plus ``global_step`` 0.

    Raises:
        OpenPCDetKeyError: a parta2 key has no OpenPCDet name.
    """
    keys = list(sd)
    out: dict[str, Tensor] = {"global_step": torch.zeros(1, dtype=torch.int64)}
    layout = _first_fc_layout(sd, True)
    unmapped = []
    for key in keys:
        try:
            name = to_openpcdet_key(key, keys)
        except KeyError:
            unmapped.append(key)
            continue
        v = sd[key]
        if key == FIRST_FC and v.dim() == 3:
            v = weight_to_dense(v)
        if key == FIRST_FC and layout is not None:
            v = _swap_blocks(v, *layout)
        if _is_fc_weight(name) and v.dim() == 2:
            v = v.unsqueeze(-1)
        if name in out:
            raise OpenPCDetKeyError(f"parta2 -> OpenPCDet: two keys map to {name}")
        out[name] = v.clone()
    if unmapped:
        raise OpenPCDetKeyError(_mismatch_message("parta2 -> OpenPCDet", [], unmapped, []))
    return out
