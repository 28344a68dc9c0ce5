//! scripts/{llff,mip360,dtu}_table.sh: the job lists of the paper's tables with
//! their exact commands (--dry-run), the SLURM array script and its submission (stub sbatch),
//! requeueing a pre-empted task (stub gsd exiting 75), and one local end-to-end table on the
//! synthetic scene.

mod common;

use gsd::train::binocular::BinocularConfig;
use gsd::train::drop_gaussian::DropConfig;
use gsd::train::opacity_decay::OpacityDecayConfig;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gsd_test_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs a table script with HOME in `tmp` (no cached points) and the test's gsd binary.
fn script(tmp: &Path, name: &str, args: &[&str], gsd: &str, path: Option<&Path>) -> Output {
    let mut c = Command::new("bash");
    c.arg(repo().join("scripts").join(name))
        .args(args)
        .env("HOME", tmp.join("home"))
        .env("GSD", gsd)
        .env_remove("GSD_LPIPS_WEIGHTS");
    if let Some(p) = path {
        let old = std::env::var("PATH").unwrap_or_default();
        c.env("PATH", format!("{}:{old}", p.display()));
    }
    let out = c.output().expect("running bash");
    eprintln!(
        "{name} {}: {}\n{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// A data folder with an empty folder per scene (what --dry-run looks at): LLFF-like ones
/// with a poses_bounds.npy, DTU ones with mask/.
fn fake_data(tmp: &Path, scenes: &[&str], file: &str) -> PathBuf {
    let data = tmp.join("data");
    for s in scenes {
        let d = data.join(s);
        std::fs::create_dir_all(&d).unwrap();
        match file {
            "mask" => std::fs::create_dir_all(d.join("mask")).unwrap(),
            f => std::fs::write(d.join(f), b"").unwrap(),
        }
    }
    data
}

const LLFF: [&str; 8] = [
    "fern", "flower", "fortress", "horns", "leaves", "orchids", "room", "trex",
];
const MIP360: [&str; 9] = [
    "bicycle", "bonsai", "counter", "flowers", "garden", "kitchen", "room", "stump", "treehill",
];
const DTU: [&str; 15] = [
    "scan8", "scan21", "scan30", "scan31", "scan34", "scan38", "scan40", "scan41", "scan45",
    "scan55", "scan63", "scan82", "scan103", "scan110", "scan114",
];

fn job_lines(text: &str) -> Vec<&str> {
    text.lines().filter(|l| !l.starts_with('#')).collect()
}

#[test]
fn llff_dry_run_lists_8_scenes_3_view_counts_3_methods() {
    let tmp = tempdir("table_llff_dry");
    let data = fake_data(&tmp, &LLFF, "poses_bounds.npy");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--dry-run",
        ],
        "/bin/gsd",
        None,
    );
    assert!(o.status.success());
    let text = stdout(&o);
    let lines = job_lines(&text);
    assert_eq!(lines.len(), 8 * 3 * 3, "{text}");
    let (d, r) = (data.display(), out.display());
    let home = tmp.join("home/.cache/gsd/fern");
    assert!(!home.exists(), "a dry run makes nothing");
    // job 0: the points of fern's 3 train views, then 3DGS, then its evaluation
    assert_eq!(
        lines[0],
        format!(
            "{}/scripts/triangulate_train_views.sh {d}/fern 3 && /bin/gsd train --scene {d}/fern \
             --views 3 --out {r}/fern/3v/3dgs --set checkpoint_every=500 --config llff && \
             /bin/gsd eval --run {r}/fern/3v/3dgs",
            repo().display()
        )
    );
    assert!(lines[1].contains(&format!(
        "--out {r}/fern/3v/none --set checkpoint_every=500 --prior none &&"
    )));
    assert!(lines[2].contains(&format!(
        "--out {r}/fern/3v/gsd --set checkpoint_every=500 --prior gsd --mono-depth dpt &&"
    )));
    assert!(lines[3].contains(&format!("triangulate_train_views.sh {d}/fern 6 &&")));
    assert!(lines[71].contains(&format!("--scene {d}/trex --views 9 --out {r}/trex/9v/gsd")));
    for v in ["3", "6", "9"] {
        let n = lines
            .iter()
            .filter(|l| l.contains(&format!(" --views {v} ")))
            .count();
        assert_eq!(n, 24, "{v} views");
    }
    // the job list the table is built from
    let jobs = std::fs::read_to_string(out.join("jobs.tsv")).unwrap();
    assert_eq!(jobs.lines().count(), 1 + 72);
    assert!(jobs.starts_with("id\tdataset\tscene\tcolumn\tmethod\trun\tnote\t"));
    assert!(jobs
        .lines()
        .nth(1)
        .unwrap()
        .starts_with("0\tllff\tfern\t3 views\t3dgs\tfern/3v/3dgs\t\t"));
}

#[test]
fn mip360_dry_run_lists_9_scenes_at_two_resolutions() {
    let tmp = tempdir("table_mip_dry");
    let data = fake_data(&tmp, &MIP360, "poses_bounds.npy");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "mip360_table.sh",
        &[
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--dry-run",
            "--iters",
            "300",
        ],
        "/bin/gsd",
        None,
    );
    assert!(o.status.success());
    let text = stdout(&o);
    let lines = job_lines(&text);
    assert_eq!(lines.len(), 9 * 2 * 3, "{text}");
    let (d, r) = (data.display(), out.display());
    assert!(
        lines[0].ends_with(&format!(
            "/bin/gsd train --scene {d}/bicycle --views 24 --out {r}/bicycle/24v_r8/3dgs --set \
         checkpoint_every=500 --config mip360 --set resolution=8 --iters 300 && /bin/gsd eval \
         --run {r}/bicycle/24v_r8/3dgs"
        )),
        "{}",
        lines[0]
    );
    assert!(lines[3].contains("--out ") && lines[3].contains("/bicycle/24v_r4/3dgs --set"));
    assert_eq!(
        lines
            .iter()
            .filter(|l| l.contains("--set resolution=8"))
            .count(),
        27
    );
    assert_eq!(
        lines
            .iter()
            .filter(|l| l.contains("--set resolution=4"))
            .count(),
        27
    );
    let jobs = std::fs::read_to_string(out.join("jobs.tsv")).unwrap();
    assert!(
        jobs.contains("\tbicycle\t24 views, 1/8 res.\t3dgs\t"),
        "{jobs}"
    );
}

#[test]
fn dtu_dry_run_lists_15_scans_without_points_step() {
    let tmp = tempdir("table_dtu_dry");
    let data = fake_data(&tmp, &DTU, "mask");
    let lp = tmp.join("lpips_vgg.safetensors");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "dtu_table.sh",
        &[
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--dry-run",
            "--lpips-weights",
            lp.to_str().unwrap(),
        ],
        "/bin/gsd",
        None,
    );
    assert!(o.status.success());
    let text = stdout(&o);
    let lines = job_lines(&text);
    assert_eq!(lines.len(), 15 * 3, "{text}");
    let (d, r) = (data.display(), out.display());
    assert_eq!(
        lines[0],
        format!(
            "/bin/gsd train --scene {d}/scan8 --views 3 --out {r}/scan8/3v/3dgs --set \
             checkpoint_every=500 --config dtu && /bin/gsd eval --run {r}/scan8/3v/3dgs \
             --masks {d}/scan8/mask --lpips-weights {} --lpips vgg",
            lp.display()
        )
    );
    assert!(lines.iter().all(|l| !l.contains("triangulate")));
}

/// The `gsd train` arguments of a --dry-run line (after `GSD train`, up to ` && `), parsed
/// and resolved as `gsd train` would (nothing is trained; without --config the dataset is
/// detected from the scene folder's files).
fn resolved_train_config(line: &str) -> gsd::train::config::TrainConfig {
    use clap::Parser;
    let train = line
        .split(" && ")
        .find(|c| c.starts_with("/bin/gsd train "))
        .unwrap_or_else(|| panic!("no train command in {line}"));
    let args = train.split(' ').skip(1);
    match gsd::cli::Cli::try_parse_from(std::iter::once("gsd").chain(args))
        .unwrap()
        .command
    {
        gsd::cli::Command::Train(a) => gsd::cli::commands_train_config(&a).unwrap(),
        _ => unreachable!("parsed train"),
    }
}

/// `--methods …,gsd_paper`: the paper's own GSD recipe beside ours (to tell its numbers from
/// ours), in every
/// table script: `--config DATASET_gsd_paper`, never `--mono-depth`; the other methods keep
/// their commands, and the default list stays 3dgs,none,gsd.
#[test]
fn gsd_paper_jobs_use_the_paper_preset_without_mono_depth() {
    for (script_name, dataset, scenes, file, views, per_scene) in [
        (
            "llff_table.sh",
            "llff",
            &LLFF[..],
            "poses_bounds.npy",
            "3",
            1,
        ),
        (
            "mip360_table.sh",
            "mip360",
            &MIP360[..],
            "poses_bounds.npy",
            "24",
            2,
        ),
        ("dtu_table.sh", "dtu", &DTU[..], "mask", "3", 1),
    ] {
        let tmp = tempdir(&format!("table_paper_{dataset}"));
        let data = fake_data(&tmp, scenes, file);
        if dataset == "dtu" {
            // `--prior gsd` (ours, resolved below) detects the format from the scene's files
            for sc in scenes {
                std::fs::write(data.join(sc).join("cameras.npz"), b"").unwrap();
            }
        }
        let out = tmp.join("out");
        let o = script(
            &tmp,
            script_name,
            &[
                "--data",
                data.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--views",
                views,
                "--methods",
                "3dgs,none,gsd,gsd_paper",
                "--dry-run",
            ],
            "/bin/gsd",
            None,
        );
        assert!(o.status.success(), "{script_name}");
        let text = stdout(&o);
        let lines = job_lines(&text);
        assert_eq!(lines.len(), scenes.len() * per_scene * 4, "{text}");
        let r = out.display();
        let with = |m: &str| -> Vec<&str> {
            lines
                .iter()
                .copied()
                .filter(|l| l.contains(&format!("/{m} --set checkpoint_every=500 ")))
                .collect()
        };
        let paper = with("gsd_paper");
        assert_eq!(paper.len(), scenes.len() * per_scene, "{text}");
        for l in &paper {
            assert!(
                l.contains(&format!(
                    " --set checkpoint_every=500 --config {dataset}_gsd_paper"
                )),
                "{l}"
            );
            assert!(!l.contains("--mono-depth") && !l.contains("--prior"), "{l}");
        }
        // the job order within a view count and resolution: 3dgs, none, gsd, gsd_paper
        let first = format!(" --out {r}/{}/{views}v", scenes[0]);
        assert!(
            lines[3].contains(&first) && lines[3].contains("/gsd_paper "),
            "{}",
            lines[3]
        );
        // ours keeps its train-view depth maps, the others stay as they were
        let ours = with("gsd");
        assert_eq!(ours.len(), paper.len());
        assert!(ours
            .iter()
            .all(|l| l.contains(" --prior gsd --mono-depth dpt")));
        assert!(with("none")
            .iter()
            .all(|l| l.contains(" --prior none") && !l.contains("--mono-depth")));
        assert!(with("3dgs")
            .iter()
            .all(|l| l.contains(&format!(" --config {dataset} "))));
        // what `gsd train` makes of the command: the preset, GSD on, none of ours
        let c = resolved_train_config(paper[0]);
        assert_eq!(c.dataset, dataset);
        assert!(c.gsd.enabled && c.gsd.from_step == 3000, "{c:?}");
        assert!(c.gsd.depth_weight > 0.0, "L_depth on the trajectory frames");
        assert_eq!(
            (
                c.section::<DropConfig>().rate,
                c.section::<OpacityDecayConfig>().factor,
                c.depth.weight,
                c.section::<BinocularConfig>().weight
            ),
            (0.0, 1.0, 0.0, 0.0),
            "{c:?}"
        );
        assert_eq!(c.depth.maps, None);
        let ours = resolved_train_config(&ours[0].replace(" --mono-depth dpt", ""));
        assert_eq!(c.gsd, ours.gsd, "the same GSD section in both recipes");
        assert!(ours.section::<DropConfig>().rate > 0.0);
        // jobs.tsv names the method, its run folder by it
        let jobs = std::fs::read_to_string(out.join("jobs.tsv")).unwrap();
        let rows: Vec<&str> = jobs
            .lines()
            .filter(|l| l.split('\t').nth(4) == Some("gsd_paper"))
            .collect();
        assert_eq!(rows.len(), paper.len(), "{jobs}");
        for l in &rows {
            let run = l.split('\t').nth(5).unwrap();
            assert!(run.ends_with("/gsd_paper") && !l.contains("\tgsd\t"), "{l}");
        }
    }
    // the synthetic scene has no _gsd_paper preset: its _gsd one (on the plain preset), again
    // without train-view depth
    let tmp = tempdir("table_paper_synthetic");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--out",
            out.to_str().unwrap(),
            "--scenes",
            "synthetic",
            "--views",
            "3",
            "--methods",
            "gsd_paper",
            "--dry-run",
        ],
        "/bin/gsd",
        None,
    );
    assert!(o.status.success());
    let text = stdout(&o);
    assert_eq!(
        text.trim_end(),
        format!(
            "/bin/gsd train --scene synthetic --views 3 --out {r}/synthetic/3v/gsd_paper --set \
             checkpoint_every=500 --config synthetic_gsd && /bin/gsd eval --run \
             {r}/synthetic/3v/gsd_paper",
            r = out.display()
        )
    );
    // the default method list is unchanged
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--out",
            out.to_str().unwrap(),
            "--scenes",
            "synthetic",
            "--views",
            "3",
            "--dry-run",
        ],
        "/bin/gsd",
        None,
    );
    let text = stdout(&o);
    let lines = job_lines(&text);
    assert_eq!(lines.len(), 3, "{text}");
    assert!(lines.iter().all(|l| !l.contains("gsd_paper")), "{text}");
}

#[test]
fn missing_scene_is_skipped_with_a_warning_and_resumed_runs_say_resume() {
    let tmp = tempdir("table_missing");
    let data = fake_data(&tmp, &["fern", "room"], "poses_bounds.npy");
    let out = tmp.join("out");
    // fern's 3-view points are cached: no triangulation; its 3dgs run has a checkpoint
    let cache = tmp.join("home/.cache/gsd/fern");
    std::fs::create_dir_all(&cache).unwrap();
    std::fs::write(cache.join("points_train_3.ply"), b"").unwrap();
    std::fs::create_dir_all(out.join("fern/3v/3dgs")).unwrap();
    std::fs::write(out.join("fern/3v/3dgs/ckpt_000500.safetensors"), b"").unwrap();
    let args = [
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--dry-run",
        "--scenes",
        "fern,trex,room",
        "--views",
        "3",
        "--methods",
        "3dgs,none",
    ];
    let o = script(&tmp, "llff_table.sh", &args, "/bin/gsd", None);
    assert!(o.status.success());
    let text = stdout(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "warning: scene folder {}/trex not found",
            data.display()
        )),
        "{err}"
    );
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 6, "{text}");
    assert!(
        lines[0].starts_with("/bin/gsd train") && lines[0].contains(" --config llff --resume &&"),
        "{}",
        lines[0]
    );
    assert!(lines[1].starts_with("/bin/gsd train") && !lines[1].contains("--resume"));
    assert_eq!(
        lines[2],
        format!(
            "# skipped llff trex 3 views 3dgs: scene folder {}/trex not found",
            data.display()
        )
    );
    assert!(lines[4].contains("triangulate_train_views.sh"));
    let tasks = std::fs::read_to_string(out.join("tasks.tsv")).unwrap();
    assert_eq!(tasks.lines().count(), 1 + 4, "{tasks}");
    // bad options are refused
    for bad in [
        ["--methods", "3dgs,foo"],
        ["--methods", "gsd_papers"],
        ["--views", "x"],
        ["--runner", "pbs"],
        ["--jobs", "0"],
    ] {
        let o = script(
            &tmp,
            "llff_table.sh",
            &[&args[..4], &bad[..]].concat(),
            "/bin/gsd",
            None,
        );
        assert_eq!(o.status.code(), Some(2), "{bad:?}");
    }
}

/// A stub command on PATH that appends its arguments to LOG and prints `reply`.
fn stub(dir: &Path, name: &str, reply: &str) {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!(
            "#!/bin/sh\necho \"$@\" >> \"{}/{name}.log\"\necho '{reply}'\n",
            dir.display()
        ),
    )
    .unwrap();
    Command::new("chmod").arg("+x").arg(&p).status().unwrap();
}

#[test]
fn slurm_array_script_and_its_submission() {
    let tmp = tempdir("table_slurm");
    let data = fake_data(&tmp, &LLFF, "poses_bounds.npy");
    let out = tmp.join("out");
    let base = [
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--runner",
        "slurm",
    ];
    // --dry-run: the scripts are written, the sbatch command printed
    let o = script(
        &tmp,
        "llff_table.sh",
        &[&base[..], &["--dry-run"]].concat(),
        "/bin/gsd",
        None,
    );
    assert!(o.status.success());
    let text = stdout(&o);
    let array = out.join("slurm/array.sbatch");
    assert!(
        text.contains(&format!("sbatch --parsable {}", array.display())),
        "{text}"
    );
    let sb = std::fs::read_to_string(&array).unwrap();
    for want in [
        "#SBATCH --array=0-71\n",
        "#SBATCH --gres=gpu:1\n",
        "#SBATCH --requeue\n",
        &format!("#SBATCH --output={}/logs/task_%a.log\n", out.display()),
        "scontrol requeue \"$SLURM_JOB_ID\"",
    ] {
        assert!(sb.contains(want), "{want} not in\n{sb}");
    }
    for f in ["slurm/array.sbatch", "slurm/collect.sbatch"] {
        let st = Command::new("bash")
            .arg("-n")
            .arg(out.join(f))
            .status()
            .unwrap();
        assert!(st.success(), "bash -n {f}");
    }
    // a stub sbatch: the array, then the table after it
    let bin = tmp.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    stub(&bin, "sbatch", "4242;cluster");
    let o = script(&tmp, "llff_table.sh", &base, "/bin/gsd", Some(&bin));
    assert!(o.status.success());
    let calls = std::fs::read_to_string(bin.join("sbatch.log")).unwrap();
    assert_eq!(
        calls,
        format!(
            "--parsable {}\n--parsable --dependency=afterany:4242 {}\n",
            array.display(),
            out.join("slurm/collect.sbatch").display()
        )
    );
}

/// A pre-empted task (gsd train exits 75 after its checkpoint) requeues itself, and the next
/// start resumes; a job that fails is named in the table with gsd's error.
#[test]
fn preempted_array_task_requeues_and_resumes() {
    let tmp = tempdir("table_requeue");
    let bin = tmp.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    stub(&bin, "scontrol", "");
    // stub gsd: train writes a checkpoint and exits 75 unless it resumes
    let gsd = bin.join("gsd");
    std::fs::write(
        &gsd,
        format!(
            "#!/bin/bash\necho \"$@\" >> {}/gsd.log\n\
             out=; prev=; for a in \"$@\"; do\n\
             case $prev in --out|--run) out=$a ;; esac; prev=$a; done\n\
             case \" $* \" in\n\
             *' train '*' --resume '*) exit 0 ;;\n\
             *' train '*) touch \"$out/ckpt_000500.safetensors\"; exit 75 ;;\n\
             *' eval '*) echo '{{}}' > \"$out/metrics.json\" ;;\n\
             esac\nexit 0\n",
            bin.display()
        ),
    )
    .unwrap();
    Command::new("chmod").arg("+x").arg(&gsd).status().unwrap();
    let out = tmp.join("out");
    let args = [
        "--out",
        out.to_str().unwrap(),
        "--runner",
        "slurm",
        "--dry-run",
        "--scenes",
        "synthetic",
        "--views",
        "3",
        "--methods",
        "none",
    ];
    let o = script(&tmp, "llff_table.sh", &args, gsd.to_str().unwrap(), None);
    assert!(o.status.success());
    let run_task = |id: &str| {
        let old = std::env::var("PATH").unwrap_or_default();
        Command::new("bash")
            .arg(out.join("slurm/array.sbatch"))
            .env("SLURM_ARRAY_TASK_ID", "0")
            .env("SLURM_JOB_ID", id)
            .env("PATH", format!("{}:{old}", bin.display()))
            .env("HOME", tmp.join("home"))
            .output()
            .unwrap()
    };
    let o = run_task("77");
    assert_eq!(
        o.status.code(),
        Some(75),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert_eq!(
        std::fs::read_to_string(bin.join("scontrol.log")).unwrap(),
        "requeue 77\n"
    );
    let o = run_task("77");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let calls = std::fs::read_to_string(bin.join("gsd.log")).unwrap();
    let lines: Vec<&str> = calls.lines().collect();
    assert_eq!(lines.len(), 3, "{calls}");
    assert!(
        lines[0].starts_with("train --scene synthetic --views 3") && !lines[0].contains("--resume")
    );
    assert!(
        lines[1].starts_with("train ") && lines[1].ends_with(" --resume"),
        "{}",
        lines[1]
    );
    assert_eq!(
        lines[2],
        format!("eval --run {}/synthetic/3v/none", out.display())
    );
    // a third start finds the job done and runs nothing
    assert!(run_task("78").status.success());
    assert_eq!(
        std::fs::read_to_string(bin.join("gsd.log"))
            .unwrap()
            .lines()
            .count(),
        3
    );
}

/// The whole local path on the synthetic scene: 2 methods trained and evaluated 2 at a time,
/// plus --prior gsd, which fails (its preset starts GSD at step 100, past --iters 20) and is
/// named in the table with gsd's error.
#[test]
fn local_run_on_the_synthetic_scene_ends_with_a_table() {
    let tmp = tempdir("table_e2e");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--scenes",
            "synthetic",
            "--views",
            "3",
            "--methods",
            "3dgs,none,gsd",
            "--iters",
            "20",
            "--jobs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ],
        env!("CARGO_BIN_EXE_gsd"),
        None,
    );
    assert!(o.status.success());
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert_eq!(md, stdout(&o));
    let row = |method: &str| -> Vec<String> {
        let prefix = format!("| {method} | synthetic |");
        let line = md
            .lines()
            .find(|l| l.starts_with(&prefix))
            .unwrap_or_else(|| panic!("no {method} row in\n{md}"));
        line.split('|')
            .map(|c| c.trim().to_string())
            .filter(|c| !c.is_empty())
            .collect()
    };
    for method in ["3dgs", "none"] {
        let cells = row(method);
        let psnr: f64 = cells[2].parse().unwrap_or_else(|_| panic!("{cells:?}"));
        let ssim: f64 = cells[3].parse().unwrap();
        assert!(
            psnr > 5.0 && psnr < 60.0 && ssim > 0.0 && ssim <= 1.0,
            "{cells:?}"
        );
        assert_eq!(
            (cells[4].as_str(), cells[5].as_str()),
            ("n/a", "1/1"),
            "{cells:?}"
        );
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("synthetic/3v/{method}/metrics.json")))
                .unwrap(),
        )
        .unwrap();
        assert_eq!(m["step"], 20);
        assert_eq!(cells[2], format!("{:.2}", m["psnr"].as_f64().unwrap()));
    }
    assert_eq!(row("gsd")[2..6], ["–", "–", "n/a", "0/1"]);
    assert!(md.contains("LPIPS n/a: no LPIPS weights"), "{md}");
    assert!(md.contains("Missing runs (1 of 3):"), "{md}");
    assert!(
        md.contains(
            "- synthetic synthetic 3 views gsd: failed: train exited with status 1: config \
             synthetic_gsd: gsd.from_step = 100 is out of range: must be in [0, 20]"
        ),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(json["tables"][0]["rows"].as_array().unwrap().len(), 6);
    assert_eq!(json["tables"][0]["missing"][0]["method"], "gsd");
    // --collect rebuilds the same table from the runs there are
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--scenes",
            "synthetic",
            "--views",
            "3",
            "--methods",
            "3dgs,none,gsd",
            "--iters",
            "20",
            "--out",
            out.to_str().unwrap(),
            "--collect",
        ],
        env!("CARGO_BIN_EXE_gsd"),
        None,
    );
    assert!(o.status.success());
    assert_eq!(stdout(&o), md);
}

/// LPIPS weights given after the runs: `gsd eval --table` scores the finished runs again and
/// fills the whole column (full-size AlexNet LPIPS with a seeded random trunk,
/// tests/fixtures/nn/lpips_alex); the failed gsd cell stays missing.
#[test]
fn lpips_weights_given_later_fill_the_column() {
    let tmp = tempdir("table_lpips");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--scenes",
            "synthetic",
            "--views",
            "3",
            "--methods",
            "none,gsd",
            "--iters",
            "10",
            "--out",
            out.to_str().unwrap(),
        ],
        env!("CARGO_BIN_EXE_gsd"),
        None,
    );
    assert!(o.status.success());
    assert!(stdout(&o).contains("LPIPS n/a: no LPIPS weights"));
    let weights = tmp.join("lpips_alex.safetensors");
    common::nets::lpips_fixture_weights("lpips_alex")
        .save(&weights, None)
        .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_gsd"))
        .args(["eval", "--table", out.join("jobs.tsv").to_str().unwrap()])
        .args([
            "--lpips-weights",
            weights.to_str().unwrap(),
            "--lpips",
            "alex",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = stdout(&o);
    assert!(
        md.contains("3 views PSNR↑ | SSIM↑ | LPIPS↓ (alex) | runs |"),
        "{md}"
    );
    assert!(!md.contains("LPIPS n/a"), "{md}");
    {
        let method = "none";
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("synthetic/3v/{method}/metrics.json")))
                .unwrap(),
        )
        .unwrap();
        assert_eq!(m["lpips_net"], "alex");
        let lp = m["lpips"].as_f64().unwrap();
        assert!(lp > 0.0, "{m}");
        let want = format!(
            "| {method} | synthetic | {:.2} | {:.3} | {lp:.3} | 1/1 |",
            m["psnr"].as_f64().unwrap(),
            m["ssim"].as_f64().unwrap()
        );
        assert!(md.contains(&want), "{want} not in\n{md}");
    }
    assert!(md.contains("| gsd | synthetic | – | – | – | 0/1 |"), "{md}");
}

/// An LLFF job whose train-view points cannot be made (here: a scene folder with an empty
/// poses_bounds.npy) fails at that step, trains nothing, and the table names the step.
#[test]
fn failed_points_step_is_named_in_the_table() {
    let tmp = tempdir("table_points_fail");
    let data = fake_data(&tmp, &["fern"], "poses_bounds.npy");
    let out = tmp.join("out");
    let o = script(
        &tmp,
        "llff_table.sh",
        &[
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--scenes",
            "fern",
            "--views",
            "3",
            "--methods",
            "3dgs",
        ],
        env!("CARGO_BIN_EXE_gsd"),
        None,
    );
    assert!(o.status.success());
    let md = stdout(&o);
    assert!(
        md.contains("- llff fern 3 views 3dgs: failed: train-view points exited with status 1: "),
        "{md}"
    );
    let log = std::fs::read_to_string(out.join("fern/3v/3dgs/job.log")).unwrap();
    assert!(!log.contains(" train --scene"), "{log}");
}

/// SIGTERM to a running job reaches `gsd train` (here a stub that writes a checkpoint and exits
/// with 75 on SIGTERM, as gsd does when pre-empted): the job exits with 75 and records no
/// failure.
#[test]
fn sigterm_reaches_gsd_train_and_the_job_exits_75() {
    let tmp = tempdir("table_sigterm");
    let bin = tmp.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let gsd = bin.join("gsd");
    std::fs::write(
        &gsd,
        format!(
            "#!/bin/bash\n\
             out=; prev=; for a in \"$@\"; do case $prev in --out) out=$a ;; esac; prev=$a; done\n\
             trap 'touch \"$out/ckpt_000500.safetensors\"; exit 75' TERM\n\
             echo started > {}/started\n\
             sleep 30 & wait\n\
             exit 1\n",
            bin.display()
        ),
    )
    .unwrap();
    Command::new("chmod").arg("+x").arg(&gsd).status().unwrap();
    let out = tmp.join("out");
    let args = [
        "--out",
        out.to_str().unwrap(),
        "--dry-run",
        "--scenes",
        "synthetic",
        "--views",
        "3",
        "--methods",
        "none",
    ];
    assert!(
        script(&tmp, "llff_table.sh", &args, gsd.to_str().unwrap(), None)
            .status
            .success()
    );
    let mut job = Command::new("bash")
        .arg(repo().join("scripts/table_lib.sh"))
        .args(["run-task", out.to_str().unwrap(), "0"])
        .env("HOME", tmp.join("home"))
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while !bin.join("started").exists() {
        assert!(start.elapsed().as_secs() < 20, "the stub gsd never started");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let st = Command::new("kill")
        .args(["-TERM", &job.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let status = job.wait().unwrap();
    assert_eq!(status.code(), Some(75));
    assert!(
        start.elapsed().as_secs() < 20,
        "the job waited for the stub's sleep"
    );
    let run = out.join("synthetic/3v/none");
    assert!(run.join("ckpt_000500.safetensors").exists());
    assert!(!run.join("FAILED").exists() && !run.join("TRAINED").exists());
}
