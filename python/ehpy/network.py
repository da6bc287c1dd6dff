"""The network builder (a network scenario assembled in Python) and ``ehpy network draw``
(docs/networks.md)."""

from __future__ import annotations

import argparse
import copy
from collections.abc import Mapping
from typing import Any

from .components import COMPONENTS
from .errors import ScenarioError
from .scenario import Scenario

__all__ = ["Network", "add_parsers"]


class Network:
    """A hydraulic network built in Python, component by component.

    The builder writes the tables of a network scenario file (``[fluid]``, ``[node.NAME]``,
    ``[network.NAME]``); :meth:`scenario` validates them as the file would be, so a network
    built here and the same TOML give the same scenario. Each method returns the builder, so
    calls chain.

    Parameters
    ----------
    fluid : mapping, optional
        The ``[fluid]`` keys: ``beta_e`` [Pa], ``rho`` [kg/m³], ``p_ref`` [Pa].
    source : str, default "<Network>"
        Where the network came from, for error messages.

    Examples
    --------
    >>> net = ehpy.Network(fluid={"rho": 850.0})
    >>> _ = net.node("S", pressure=1e7).node("T", pressure=0.0).node("P", volume=1e-5)
    >>> _ = net.add("in", "orifice", a="S", b="P", area=1e-6).add("out", "laminar", a="P", b="T", g=1e-11)
    >>> sc = net.scenario(sim={"t_end": 0.01})
    >>> sc.model, sc.get("network.in.area"), sc.get("fluid.rho")
    ('network', 1e-06, 850.0)
    """

    def __init__(self, fluid: Mapping[str, Any] | None = None, source: str = "<Network>"):
        self.source = source
        self.fluid: dict[str, Any] = dict(fluid or {})
        self.nodes: dict[str, dict[str, Any]] = {}
        self.components: dict[str, dict[str, Any]] = {}

    def node(self, name: str, **params: Any) -> Network:
        """Add a hydraulic node.

        Parameters
        ----------
        name : str
            The node's name (a letter, then letters, digits or _).
        **params
            ``volume`` [m³], ``p0`` [Pa], ``beta_e`` [Pa]; or ``pressure`` (a number, a table
            ``{"t": [...], "p": [...]}`` or ``{"sine": {...}}``) for a fixed node.

        Returns
        -------
        Network
            This builder.

        Raises
        ------
        ScenarioError
            For a name given twice.

        Examples
        --------
        >>> net = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-4, p0=1e5)
        >>> sorted(net.nodes)
        ['P', 'T']
        """
        if name in self.nodes:
            raise ScenarioError(self.source, f"node.{name}", params, "a node of that name is already added")
        self.nodes[name] = dict(params)
        return self

    def add(self, name: str, type: str, ports: Mapping[str, str] | None = None, **values: Any) -> Network:
        """Add a component, its ports joined to nodes by keyword.

        Parameters
        ----------
        name : str
            The component's name, the ``NAME`` of its keys (``network.NAME.PARAM``).
        type : str
            A component type of docs/networks.md (``"orifice"``, ``"pump"``, ``"cylinder"``, …).
        ports : mapping, optional
            Port to node, for ports that are no Python name (a pump's ``in``; ``in_=`` works too).
        **values
            Each port of the type by its name (``a="P"``), and parameters (``cd=0.61``).

        Returns
        -------
        Network
            This builder.

        Raises
        ------
        ScenarioError
            For an unknown type, a keyword that is neither a port nor a parameter of the type, or
            a name given twice (the scenario checks the rest).

        Examples
        --------
        >>> net = ehpy.Network().add("pump", "pump", in_="T", out="P", d=2e-6)
        >>> net.components["pump"]["ports"]
        {'in': 'T', 'out': 'P'}
        """
        key = f"network.{name}"
        if name in self.components:
            raise ScenarioError(self.source, key, type, "a component of that name is already added")
        if type not in COMPONENTS:
            from .models.network import _suggest
            raise ScenarioError(self.source, f"{key}.type", type, "unknown component type"
                                + (_suggest(type, COMPONENTS) or ";") + " types: " + ", ".join(COMPONENTS))
        comp = COMPONENTS[type]
        known = comp.ports
        joined = dict(ports or {})
        params: dict[str, Any] = {}
        for k, v in values.items():
            port = k[:-1] if k.endswith("_") and k[:-1] in known else k
            if port in known:
                joined[port] = v
            elif k in comp.params:
                params[k] = v
            else:  # a keyword is a port or a parameter: a slip may be either
                from .models.network import _a, _suggest
                raise ScenarioError(self.source, f"{key}.{k}", v, f"not a port or parameter of {_a(type)}"
                                    + (_suggest(k, [*known, *comp.params]) or ";") + " ports: " + ", ".join(known)
                                    + "; parameters: " + ", ".join(comp.params))
        self.components[name] = {"type": type, "ports": joined, **params}
        return self

    def to_dict(self, sim: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The network as the tables of a scenario file.

        Parameters
        ----------
        sim : mapping, optional
            The ``[sim]`` keys (``dt``, ``t_end``, ``method``, …).

        Returns
        -------
        dict
            ``model``, ``sim``, ``fluid``, ``node`` and ``network``, as a TOML file parses.

        Examples
        --------
        >>> ehpy.Network().node("T", pressure=0.0).to_dict()["node"]
        {'T': {'pressure': 0.0}}
        """
        out: dict[str, Any] = {"model": "network"}
        if sim:
            out["sim"] = dict(sim)
        if self.fluid:
            out["fluid"] = dict(self.fluid)
        out["node"] = copy.deepcopy(self.nodes)
        out["network"] = copy.deepcopy(self.components)
        return out

    def scenario(self, sim: Mapping[str, Any] | None = None) -> Scenario:
        """The network as a validated scenario.

        Parameters
        ----------
        sim : mapping, optional
            The ``[sim]`` keys (``dt``, ``t_end``, ``method``, ``save_every``, ``t_skip``, …).

        Returns
        -------
        Scenario
            The scenario, as the same TOML file would give it.

        Raises
        ------
        ScenarioError
            For anything the file would be refused for (an unknown port or node, a port left
            unjoined, a value out of range), with the same one-line message.

        Examples
        --------
        >>> net = ehpy.Network().node("S", pressure=1e6).node("T", pressure=0.0)
        >>> sc = net.add("o", "orifice", a="S", b="T").scenario(sim={"t_end": 0.001})
        >>> sc.get("sim.t_end")
        0.001
        """
        return Scenario(self.to_dict(sim), self.source)

    def __repr__(self) -> str:
        return f"Network({len(self.nodes)} nodes, {len(self.components)} components)"


def cmd_draw(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .plots.base import FORMATS
    from .result import check_out_file
    from .scenario import load_scenario_arg as _scenario
    if Path(args.out).suffix.lower() not in FORMATS:
        raise ScenarioError("--out", "--out", args.out, "the file must end in " + " or ".join(FORMATS))
    check_out_file("--out", args.out)
    sc = _scenario(args.scenario, args.set)
    if sc.model != "network":
        raise ScenarioError(sc.source, "model", sc.model, 'ehpy network draw draws a network: model = "network"')
    from .plots.network import draw_network
    draw_network(sc.resolved, args.out, title=args.title or sc.source)
    print(f"wrote {args.out}")
    return 0


def add_parsers(sub: Any) -> None:
    """``ehpy network draw SCENARIO --out net.png``."""
    p = sub.add_parser("network", help="networks: draw one (nodes, components, ports)")
    nsub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    d = nsub.add_parser("draw", help="draw a network scenario's nodes, components and ports")
    d.add_argument("scenario", help="a network scenario file (model = \"network\") or a built-in name")
    d.add_argument("--out", required=True, help="the picture (.png, .svg or .pdf)")
    d.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key (repeatable)")
    d.add_argument("--title", help="the picture's title (default: the scenario)")
    d.set_defaults(func=cmd_draw)
