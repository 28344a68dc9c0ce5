#!/usr/bin/env bash
# Triangulates SfM points from the N few-shot train views of an LLFF-layout
# scene (poses_bounds.npy + images*/) with the known poses, and writes
# CACHE/points_train_N.ply (x y z red green blue), which `gsd` reads for
# --init sfm-train.
#
#   scripts/triangulate_train_views.sh SCENE_DIR N [CACHE]
#
# CACHE defaults to ~/.cache/gsd/$(basename SCENE_DIR). Needs colmap
# (Debian: apt-get install -y colmap) and python3 (no numpy needed).
# The split is gsd's: test = every 8th image, train = round(linspace(0,
# R-1, N)) over the R others. Features run on the CPU (SIFT, exhaustive
# matching), then point_triangulator with the poses held fixed.
set -euo pipefail

if [ $# -lt 2 ]; then
    echo "usage: $0 SCENE_DIR N [CACHE]" >&2
    exit 2
fi
SCENE=$(cd "$1" && pwd)
N=$2
CACHE=${3:-$HOME/.cache/gsd/$(basename "$SCENE")}
command -v colmap >/dev/null || { echo "colmap not found: apt-get install -y colmap" >&2; exit 1; }
command -v python3 >/dev/null || { echo "python3 not found" >&2; exit 1; }
[ -f "$SCENE/poses_bounds.npy" ] || { echo "$SCENE/poses_bounds.npy not found (LLFF layout needed)" >&2; exit 1; }

WORK=$CACHE/triangulate_$N
rm -rf "$WORK"
mkdir -p "$WORK/images" "$WORK/sparse_in" "$WORK/sparse_out" "$WORK/sparse_txt"
export QT_QPA_PLATFORM=offscreen

# 1. Pick the train views, link their images (largest available), and write
#    the camera intrinsics as "fx,fy,cx,cy" for the feature extractor.
python3 - "$SCENE" "$N" "$WORK" <<'PY'
import ast, os, struct, sys

scene, n, work = sys.argv[1], int(sys.argv[2]), sys.argv[3]

def read_npy(path):
    data = open(path, "rb").read()
    assert data[:6] == b"\x93NUMPY", path + ": not a .npy file"
    if data[6] == 1:
        hlen, start = struct.unpack("<H", data[8:10])[0], 10
    else:
        hlen, start = struct.unpack("<I", data[8:12])[0], 12
    header = ast.literal_eval(data[start:start + hlen].decode("latin1"))
    assert header["descr"] == "<f8" and not header["fortran_order"], header
    rows, cols = header["shape"]
    vals = struct.unpack("<%dd" % (rows * cols), data[start + hlen:start + hlen + 8 * rows * cols])
    return [vals[r * cols:(r + 1) * cols] for r in range(rows)]

poses = read_npy(os.path.join(scene, "poses_bounds.npy"))

# Largest images: images/, else images_K with the smallest K.
folders = [d for d in os.listdir(scene) if d == "images" or (d.startswith("images_") and d[7:].isdigit())]
assert folders, scene + ": no images folder"
folder = min(folders, key=lambda d: 1 if d == "images" else int(d[7:]))
exts = (".png", ".jpg", ".jpeg")
names = sorted(f for f in os.listdir(os.path.join(scene, folder)) if f.lower().endswith(exts))
assert len(names) == len(poses), "%d images but %d poses" % (len(names), len(poses))

test = [i for i in range(len(names)) if i % 8 == 0]
rest = [i for i in range(len(names)) if i % 8 != 0]
assert 0 < n <= len(rest), "N must be 1..%d" % len(rest)
# numpy's linspace (i * step) and round-half-to-even, as gsd computes it.
step = 0.0 if n == 1 else (len(rest) - 1) / (n - 1)
pos = [round(k * step) for k in range(n)]
train = [rest[p] for p in pos]

def image_size(path):
    with open(path, "rb") as f:
        head = f.read(32)
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return struct.unpack(">II", head[16:24])
    # JPEG: walk the markers to the first SOF.
    with open(path, "rb") as f:
        f.read(2)
        while True:
            marker, = struct.unpack(">H", f.read(2))
            length, = struct.unpack(">H", f.read(2))
            if 0xFFC0 <= marker <= 0xFFCF and marker not in (0xFFC4, 0xFFC8, 0xFFCC):
                f.read(1)
                h, w = struct.unpack(">HH", f.read(4))
                return w, h
            f.read(length - 2)

w, h = image_size(os.path.join(scene, folder, names[train[0]]))
hh, ww, f = poses[0][4], poses[0][9], poses[0][14]
fx, fy = f * w / ww, f * h / hh
with open(os.path.join(work, "camera_params.txt"), "w") as out:
    out.write("%.10f,%.10f,%.10f,%.10f" % (fx, fy, w / 2.0, h / 2.0))
with open(os.path.join(work, "cameras.txt"), "w") as out:
    out.write("1 PINHOLE %d %d %.10f %.10f %.10f %.10f\n" % (w, h, fx, fy, w / 2.0, h / 2.0))

def w2c(row):
    # poses_bounds row: 3x5 [R | c | hwf] camera-to-world, columns [down, right, backwards].
    m = [row[r * 5:(r + 1) * 5] for r in range(3)]
    c2w = [[m[r][1], m[r][0], -m[r][2]] for r in range(3)]  # OpenCV: right, down, forward
    rot = [[c2w[c][r] for c in range(3)] for r in range(3)]
    center = [m[r][3] for r in range(3)]
    t = [-sum(rot[r][k] * center[k] for k in range(3)) for r in range(3)]
    return rot, t

def quat(r):
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > 0:
        s = (tr + 1.0) ** 0.5 * 2
        return [0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    if r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = (1.0 + r[0][0] - r[1][1] - r[2][2]) ** 0.5 * 2
        return [(r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s]
    if r[1][1] > r[2][2]:
        s = (1.0 + r[1][1] - r[0][0] - r[2][2]) ** 0.5 * 2
        return [(r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s]
    s = (1.0 + r[2][2] - r[0][0] - r[1][1]) ** 0.5 * 2
    return [(r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s]

with open(os.path.join(work, "train_poses.txt"), "w") as out:
    for i in train:
        src = os.path.join(scene, folder, names[i])
        os.symlink(src, os.path.join(work, "images", names[i]))
        rot, t = w2c(poses[i])
        q = quat(rot)
        out.write("%s %s\n" % (names[i], " ".join("%.12f" % v for v in q + t)))
print("train views %s from %s/ (%dx%d), test views %s" % (train, folder, w, h, test))
PY

# 2. CPU SIFT features with the known intrinsics, exhaustive matching.
colmap feature_extractor --database_path "$WORK/database.db" --image_path "$WORK/images" \
    --ImageReader.camera_model PINHOLE --ImageReader.single_camera 1 \
    --ImageReader.camera_params "$(cat "$WORK/camera_params.txt")" \
    --SiftExtraction.use_gpu 0 >"$WORK/feature_extractor.log" 2>&1
colmap exhaustive_matcher --database_path "$WORK/database.db" \
    --SiftMatching.use_gpu 0 >"$WORK/exhaustive_matcher.log" 2>&1

# 3. The input model must use the database's image and camera ids.
python3 - "$WORK" <<'PY'
import os, sqlite3, sys
work = sys.argv[1]
db = sqlite3.connect(os.path.join(work, "database.db"))
ids = dict(db.execute("SELECT name, image_id FROM images"))
cam_ids = [c for (c,) in db.execute("SELECT camera_id FROM cameras")]
assert len(cam_ids) == 1, "expected one camera in the database, got %d" % len(cam_ids)
cam = open(os.path.join(work, "cameras.txt")).read().split(" ", 1)[1]
open(os.path.join(work, "sparse_in", "cameras.txt"), "w").write("%d %s" % (cam_ids[0], cam))
with open(os.path.join(work, "sparse_in", "images.txt"), "w") as out:
    for line in open(os.path.join(work, "train_poses.txt")):
        name, *vals = line.split()
        out.write("%d %s %d %s\n\n" % (ids[name], " ".join(vals), cam_ids[0], name))
open(os.path.join(work, "sparse_in", "points3D.txt"), "w").close()
PY

# 4. Triangulate with the poses and intrinsics held fixed. Two-view tracks
#    are kept: COLMAP drops them by default, which with 3 views leaves only
#    the points seen by all three (fern: 243 instead of ~1170).
colmap point_triangulator --database_path "$WORK/database.db" --image_path "$WORK/images" \
    --input_path "$WORK/sparse_in" --output_path "$WORK/sparse_out" \
    --Mapper.ba_refine_focal_length 0 --Mapper.ba_refine_principal_point 0 \
    --Mapper.ba_refine_extra_params 0 --Mapper.tri_ignore_two_view_tracks 0 \
    >"$WORK/point_triangulator.log" 2>&1
colmap model_converter --input_path "$WORK/sparse_out" --output_path "$WORK/sparse_txt" \
    --output_type TXT >"$WORK/model_converter.log" 2>&1

# 5. points3D.txt -> PLY.
python3 - "$WORK/sparse_txt/points3D.txt" "$CACHE/points_train_$N.ply" <<'PY'
import sys
rows = []
for line in open(sys.argv[1]):
    if line.startswith("#") or not line.strip():
        continue
    p = line.split()
    rows.append("%s %s %s %s %s %s" % tuple(p[1:7]))
with open(sys.argv[2], "w") as out:
    out.write("ply\nformat ascii 1.0\nelement vertex %d\n" % len(rows))
    out.write("property float x\nproperty float y\nproperty float z\n")
    out.write("property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    out.write("\n".join(rows) + ("\n" if rows else ""))
print("%d points -> %s" % (len(rows), sys.argv[2]))
PY
