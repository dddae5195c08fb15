//! `actor render`: one episode drawn as an SVG (the map, the obstacles with
//! their collision range, the target, the robot's path, and at a few moments
//! the robot's edges shaded by their FAM attention), or animated as a GIF
//! (the robot moving, its attention edges changing, one frame every few
//! steps with the step and the return so far).

use std::fmt::Write;

use glam::Vec2;

use crate::policy::Policy;
use crate::tools::eval::{run_episode, EpisodeOutcome};
use crate::world::fam::Fam;
use crate::world::World;
use model::config::Config;

/// How many moments of the episode show the robot's attention.
const MOMENTS: usize = 4;
/// Pixels per metre.
const SCALE: f32 = 130.0;
/// Margin around the map, pixels.
const MARGIN: f32 = 20.0;
/// Height of the caption band, pixels.
const CAPTION: f32 = 76.0;

/// The robot at one step: where it was and its edges' attention.
struct Snapshot {
    step: usize,
    position: Vec2,
    heading: Vec2,
    /// `(other node position, attention of robot -> other)`.
    edges: Vec<(Vec2, f32)>,
}

/// Runs one episode and returns the SVG document with its outcome.
pub fn render_episode(
    config: &Config,
    policy: &mut dyn Policy,
    seed: u64,
) -> anyhow::Result<(String, EpisodeOutcome)> {
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&config.world, &config.reward)?;
    let mut path: Vec<(Vec2, bool)> = Vec::new();
    let mut snapshots: Vec<Snapshot> = Vec::new();
    let collision = config.world.collision_distance();
    let outcome = run_episode(&mut world, &fam, policy, seed, |w, obs| {
        let p = w.position();
        let colliding = w.obstacles().iter().any(|o| o.distance(p) < collision);
        path.push((p, colliding));
        let node = |i: usize| Vec2::new(obs.nodes[i][0], obs.nodes[i][1]);
        snapshots.push(Snapshot {
            step: path.len() - 1,
            position: p,
            heading: w.heading(),
            edges: (1..obs.n_nodes())
                .map(|k| (node(k), obs.attention[0][k]))
                .collect(),
        });
    })?;
    // Keep MOMENTS snapshots spread over the episode, the first step included.
    let last = snapshots.len().saturating_sub(1);
    let mut picks: Vec<usize> = (0..MOMENTS).map(|m| m * last / (MOMENTS - 1)).collect();
    picks.dedup();
    let moments: Vec<&Snapshot> = picks.iter().map(|&i| &snapshots[i]).collect();
    let svg = draw(config, &world, &path, &moments, policy.name(), seed, &outcome);
    Ok((svg, outcome))
}

/// The robot at one step of an animation.
struct Frame {
    step: u32,
    position: Vec2,
    heading: Vec2,
    episode_return: f32,
    /// `(other node position, attention of robot -> other)`.
    edges: Vec<(Vec2, f32)>,
}

/// Side of a GIF frame's map, pixels.
const GIF_MAP: u32 = 420;
/// Height of a GIF frame's caption band, pixels.
const GIF_CAPTION: u32 = 44;

/// Runs one episode and returns it as an animated GIF, one frame every
/// `every` steps (and the last), with its outcome and the frame count.
pub fn render_gif(
    config: &Config,
    policy: &mut dyn Policy,
    seed: u64,
    every: usize,
) -> anyhow::Result<(Vec<u8>, EpisodeOutcome, usize)> {
    anyhow::ensure!(every >= 1, "a frame every {every} steps: must be at least 1");
    let fam = Fam::new(&config.fam);
    let mut world = World::new(&config.world, &config.reward)?;
    let mut steps: Vec<Frame> = Vec::new();
    let outcome = run_episode(&mut world, &fam, policy, seed, |w, obs| {
        let node = |i: usize| Vec2::new(obs.nodes[i][0], obs.nodes[i][1]);
        steps.push(Frame {
            step: w.steps(),
            position: w.position(),
            heading: Vec2::new(obs.nodes[0][4], obs.nodes[0][5]),
            episode_return: w.episode_return(),
            edges: (1..obs.n_nodes())
                .map(|k| (node(k), obs.attention[0][k]))
                .collect(),
        });
    })?;
    let last = steps.len() - 1;
    let picks: Vec<usize> = (0..=last).filter(|&k| k % every == 0 || k == last).collect();
    crate::tools::font::register_plot_font()?;
    let (w, h) = (GIF_MAP, GIF_MAP + GIF_CAPTION);
    let mut gif_bytes = Vec::new();
    {
        let mut encoder = gif::Encoder::new(&mut gif_bytes, w as u16, h as u16, &[])?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        let mut rgb = vec![0u8; (w * h * 3) as usize];
        let path: Vec<Vec2> = steps.iter().map(|f| f.position).collect();
        for &k in &picks {
            draw_frame(
                &mut rgb,
                (w, h),
                config,
                &world,
                &path[..=k],
                &steps[k],
                &outcome,
                k == last,
            )?;
            let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, &rgb, 20);
            frame.delay = if k == last { 150 } else { 6 };
            encoder.write_frame(&frame)?;
        }
    }
    Ok((gif_bytes, outcome, picks.len()))
}

/// One GIF frame into `rgb`.
#[allow(clippy::too_many_arguments)]
fn draw_frame(
    rgb: &mut [u8],
    (w, h): (u32, u32),
    config: &Config,
    world: &World,
    path: &[Vec2],
    now: &Frame,
    outcome: &EpisodeOutcome,
    is_last: bool,
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let c = &config.world;
    let half = c.map_size / 2.0;
    let scale = w as f32 / c.map_size;
    let px = |p: Vec2| (((p.x + half) * scale) as i32, ((half - p.y) * scale) as i32);
    let len = |m: f32| ((m * scale) as i32).max(1);
    let root = BitMapBackend::with_buffer(rgb, (w, h)).into_drawing_area();
    let err = |e| anyhow::anyhow!("drawing a frame: {e:?}");
    root.fill(&WHITE).map_err(err)?;
    root.draw(&Rectangle::new(
        [(0, 0), (w as i32, w as i32)],
        RGBColor(244, 244, 240).filled(),
    ))
    .map_err(err)?;
    let grey = RGBColor(138, 138, 138);
    for &o in world.obstacles() {
        root.draw(&Circle::new(px(o), len(c.obstacle_radius), grey.filled()))
            .map_err(err)?;
        root.draw(&Circle::new(
            px(o),
            len(c.collision_distance()),
            grey.stroke_width(1),
        ))
        .map_err(err)?;
    }
    let green = RGBColor(34, 170, 34);
    root.draw(&Circle::new(
        px(world.target()),
        len(c.reach_distance()),
        green.stroke_width(1),
    ))
    .map_err(err)?;
    root.draw(&Circle::new(
        px(world.target()),
        len(c.target_radius),
        green.filled(),
    ))
    .map_err(err)?;
    for &(other, a) in &now.edges {
        let shade = a.clamp(0.0, 1.0) as f64;
        let style = RGBColor(224, 112, 0)
            .mix(0.1 + 0.9 * shade)
            .stroke_width(1 + (3.0 * shade) as u32);
        root.draw(&PathElement::new(vec![px(now.position), px(other)], style))
            .map_err(err)?;
    }
    let blue = RGBColor(16, 80, 192);
    root.draw(&PathElement::new(
        path.iter().map(|&p| px(p)).collect::<Vec<_>>(),
        blue.stroke_width(2),
    ))
    .map_err(err)?;
    root.draw(&Circle::new(
        px(now.position),
        len(c.robot_radius),
        blue.mix(0.4).filled(),
    ))
    .map_err(err)?;
    root.draw(&PathElement::new(
        vec![
            px(now.position),
            px(now.position + now.heading * c.robot_radius * 1.6),
        ],
        blue.stroke_width(2),
    ))
    .map_err(err)?;
    let font = ("sans-serif", 15).into_font();
    let mut caption = format!("step {}, return so far {:.2}", now.step, now.episode_return);
    if is_last {
        let cause = format!("{:?}", outcome.cause).to_lowercase();
        caption = format!(
            "{cause} after {} steps, return {:.2}",
            outcome.steps, outcome.episode_return
        );
    }
    root.draw(&Text::new(caption, (8, w as i32 + 6), font.clone()))
        .map_err(err)?;
    root.draw(&Text::new(
        "orange: the robot's edges, by FAM attention".to_string(),
        (8, w as i32 + 25),
        ("sans-serif", 12).into_font().color(&RGBColor(85, 85, 85)),
    ))
    .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

fn draw(
    config: &Config,
    world: &World,
    path: &[(Vec2, bool)],
    moments: &[&Snapshot],
    policy: String,
    seed: u64,
    outcome: &EpisodeOutcome,
) -> String {
    let c = &config.world;
    let half = c.map_size / 2.0;
    let size = c.map_size * SCALE + 2.0 * MARGIN;
    let px = |p: Vec2| (MARGIN + (p.x + half) * SCALE, MARGIN + (half - p.y) * SCALE);
    let len = |m: f32| m * SCALE;
    let cause = format!("{:?}", outcome.cause).to_lowercase();
    let headline = format!(
        "policy {policy}, {n} obstacles, seed {seed}: {cause} after {steps} steps, return {ret:.2}{coll}",
        n = world.obstacle_count(),
        steps = outcome.steps,
        ret = outcome.episode_return,
        coll = if outcome.collided {
            ", collided"
        } else {
            ", no collision"
        }
    );
    // The caption wraps inside the picture: about 0.55 em a character.
    let lines: Vec<(String, f32, &str)> = wrap(&headline, ((size - 2.0 * MARGIN) / (14.0 * 0.55)) as usize)
        .into_iter()
        .map(|l| (l, 14.0, "#000"))
        .chain(
            [
                "orange: the robot's edges at the marked moments, width and opacity by FAM attention",
                "dashed: collision and reach ranges, map limit; red path: inside a collision range",
            ]
            .iter()
            .flat_map(|l| wrap(l, ((size - 2.0 * MARGIN) / (12.0 * 0.55)) as usize))
            .map(|l| (l, 12.0, "#555")),
        )
        .collect();
    let caption_height = lines.iter().map(|(_, font, _)| font + 4.0).sum::<f32>() + 16.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#,
        w = size,
        h = size + caption_height.max(CAPTION)
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    let (x0, y0) = px(Vec2::new(-half, half));
    let _ = writeln!(
        s,
        r##"<rect x="{x0}" y="{y0}" width="{m}" height="{m}" fill="#f4f4f0" stroke="#444"/>"##,
        m = len(c.map_size)
    );
    let (lx, ly) = px(Vec2::new(-c.map_limit, c.map_limit));
    let _ = writeln!(
        s,
        r##"<rect x="{lx}" y="{ly}" width="{m}" height="{m}" fill="none" stroke="#c33" stroke-dasharray="6 4"><title>map limit |x|, |y| &lt; {limit}</title></rect>"##,
        m = len(2.0 * c.map_limit),
        limit = c.map_limit
    );
    for (i, &o) in world.obstacles().iter().enumerate() {
        let (x, y) = px(o);
        let _ = writeln!(
            s,
            r##"<circle cx="{x}" cy="{y}" r="{r}" fill="#8a8a8a"><title>obstacle {i}</title></circle><circle cx="{x}" cy="{y}" r="{rc}" fill="none" stroke="#8a8a8a" stroke-dasharray="3 3"/>"##,
            r = len(c.obstacle_radius),
            rc = len(c.collision_distance())
        );
    }
    let (tx, ty) = px(world.target());
    let _ = writeln!(
        s,
        r##"<circle cx="{tx}" cy="{ty}" r="{rr}" fill="none" stroke="#2a2" stroke-dasharray="3 3"/><circle cx="{tx}" cy="{ty}" r="{r}" fill="#2a2"><title>target</title></circle>"##,
        r = len(c.target_radius),
        rr = len(c.reach_distance())
    );

    // Attention at a few moments: robot -> node edges, darker = stronger.
    for snap in moments {
        let (rx, ry) = px(snap.position);
        for &(other, a) in &snap.edges {
            let (ox, oy) = px(other);
            let shade = a.clamp(0.0, 1.0);
            let _ = writeln!(
                s,
                r##"<line x1="{rx:.1}" y1="{ry:.1}" x2="{ox:.1}" y2="{oy:.1}" stroke="#e07000" stroke-width="{w:.2}" stroke-opacity="{o:.3}"><title>step {step}: attention {a:.4}</title></line>"##,
                w = 0.5 + 3.5 * shade,
                o = 0.08 + 0.92 * shade,
                step = snap.step
            );
        }
    }
    // The path, red where the robot is inside an obstacle's collision range.
    for pair in path.windows(2) {
        let ((a, _), (b, hit)) = (pair[0], pair[1]);
        let ((x1, y1), (x2, y2)) = (px(a), px(b));
        let colour = if hit { "#d01010" } else { "#1050c0" };
        let _ = writeln!(
            s,
            r#"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="{colour}" stroke-width="2"/>"#
        );
    }
    for snap in moments {
        let (rx, ry) = px(snap.position);
        let (hx, hy) = px(snap.position + snap.heading * c.robot_radius * 1.6);
        let _ = writeln!(
            s,
            r##"<circle cx="{rx:.1}" cy="{ry:.1}" r="{r}" fill="#1050c0" fill-opacity="0.35" stroke="#1050c0"/><line x1="{rx:.1}" y1="{ry:.1}" x2="{hx:.1}" y2="{hy:.1}" stroke="#1050c0" stroke-width="2"/><text x="{tx:.1}" y="{ty:.1}" fill="#1050c0">t={step}</text>"##,
            r = len(c.robot_radius),
            tx = rx + 8.0,
            ty = ry - 8.0,
            step = snap.step
        );
    }
    let mut y = size + 4.0;
    for (line, font, fill) in &lines {
        y += font + 4.0;
        let _ = writeln!(
            s,
            r##"<text x="{MARGIN}" y="{y:.1}" font-size="{font}" fill="{fill}">{}</text>"##,
            xml_escape(line)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// `text` cut into lines of at most `width` characters at spaces, a word
/// longer than a line (a path, say) cut where the line ends.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let width = width.max(1);
    let mut lines = vec![String::new()];
    let words = text.split(' ').flat_map(|w| {
        let chars: Vec<char> = w.chars().collect();
        chars
            .chunks(width)
            .map(|c| c.iter().collect::<String>())
            .collect::<Vec<_>>()
    });
    for word in words {
        let line = lines.last_mut().expect("one line at least");
        if !line.is_empty() && line.len() + 1 + word.len() > width {
            lines.push(word);
        } else {
            if !line.is_empty() {
                line.push(' ');
            }
            line.push_str(&word);
        }
    }
    lines
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::apf::Apf;

    #[test]
    fn an_episode_draws_every_part() {
        let c = Config::default();
        let mut apf = Apf::new(&c.apf, &c.world);
        let (svg, outcome) = render_episode(&c, &mut apf, 4).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<title>obstacle").count(), 7);
        assert!(svg.contains("<title>target</title>"));
        assert!(svg.matches("attention").count() >= MOMENTS * 8);
        assert!(svg.matches("stroke-width=\"2\"/>").count() as u32 >= outcome.steps - 1);
    }

    #[test]
    fn a_long_caption_wraps_inside_the_picture() {
        let lines = wrap("a b c dddd eeeee", 5);
        assert_eq!(lines, ["a b c", "dddd", "eeeee"]);
        assert!(lines.iter().all(|l| l.len() <= 5));
        assert_eq!(wrap("abcdefgh", 3), ["abc", "def", "gh"]);
        let c = Config::default();
        let apf = Apf::new(&c.apf, &c.world);
        let long_name = "runs/a-very-long-run-directory-name/checkpoints/iter-00300.safetensors".repeat(2);
        let mut named = Named(apf, long_name);
        let (svg, _) = render_episode(&c, &mut named, 4).unwrap();
        let attr = |l: &str, k: &str| -> f32 {
            l.split(&format!("{k}=\""))
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap()
                .parse()
                .unwrap()
        };
        let header = svg.lines().next().unwrap();
        let (width, height) = (attr(header, "width"), attr(header, "height"));
        let captions: Vec<&str> = svg
            .lines()
            .filter(|l| l.starts_with(&format!("<text x=\"{MARGIN}\"")))
            .collect();
        assert!(captions.len() >= 4, "the name wraps onto lines of its own");
        for l in captions {
            let text = l.split('>').nth(1).unwrap().split('<').next().unwrap();
            let font = attr(l, "font-size");
            assert!(MARGIN + text.len() as f32 * 0.55 * font <= width, "{text}");
            assert!(attr(l, "y") < height, "{text} below the picture");
        }
    }

    /// APF under another name.
    struct Named(Apf, String);

    impl Policy for Named {
        fn name(&self) -> String {
            self.1.clone()
        }

        fn act(&mut self, obs: &crate::world::observation::GraphObservation) -> anyhow::Result<[f32; 2]> {
            self.0.act(obs)
        }
    }
}
