//! The one font every picture draws its text with, embedded (DejaVu Sans,
//! its licence in `actor/assets/`), so that no system font is needed.

use plotters::style::{register_font, FontStyle};

/// Registers DejaVu Sans as plotters' `sans-serif`.
pub fn register_plot_font() -> anyhow::Result<()> {
    static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
    register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("cannot load the plot font"))
}
