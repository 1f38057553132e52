//! The presets of `levee preset` and of the service's dashboard: the paper's simulation, a small
//! one for trying things, and verification set-ups.

/// Name, short label (what it is and how long it runs) and document of each preset.
pub const PRESETS: [(&str, &str, &str); 3] = [
    (
        "el-shamy",
        "the paper's run: 22,303 grains at 100 g (about 100 min on 2 cores)",
        include_str!("../../api/examples/el-shamy.json"),
    ),
    (
        "quick-levee",
        "the same story with 1,600 coarser grains (about 1 min on 2 cores)",
        include_str!("../../api/examples/quick-levee.json"),
    ),
    (
        "ergun-column",
        "verification: upward flow through a frozen bed (Ergun)",
        include_str!("../../api/examples/ergun-column.json"),
    ),
];
