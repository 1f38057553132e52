//! The presets of `levee preset` and of the service's dashboard: the paper's simulation, a small
//! one for trying things, and verification set-ups.

/// Name, one-line description and document of each preset.
pub const PRESETS: [(&str, &str, &str); 3] = [
    (
        "el-shamy",
        "the paper's simulation (Table 1: 22,303 grains, 100 g, 100 Pa/s, tailwater 1.0 m)",
        include_str!("../../api/examples/el-shamy.json"),
    ),
    (
        "quick-levee",
        "the same story with about 1,600 coarser grains",
        include_str!("../../api/examples/quick-levee.json"),
    ),
    (
        "ergun-column",
        "verification: upward flow through a frozen bed (Ergun)",
        include_str!("../../api/examples/ergun-column.json"),
    ),
];
