"""Data where it lives: building from and training on s3:// (a real S3 API on 127.0.0.1, moto's
server mode, started here) and http:// (python -m http.server's handler), against the local copies."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

pytest.importorskip("s3fs")
pytest.importorskip("moto")

from scr_ft import fs, settings
from scr_ft.errors import ClipError, ManifestError
from scr_ft.sources.base import SourceError, clip_path, read_json
from tests.conftest import cli, demo_recipe_dict, write_recipe
from tests.remote_servers import DroppingProxy, http_folder, s3_server, upload


@pytest.fixture(scope="module")
def s3(tmp_path_factory, sample_root):
    """An S3 endpoint holding the sample data (bucket `lab`, prefix `sample/`), with the standard
    environment pointing at it; the media cache in a fresh folder."""
    with pytest.MonkeyPatch.context() as mp, s3_server() as endpoint:
        mp.setenv("AWS_ACCESS_KEY_ID", "testing")
        mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        mp.setenv("AWS_DEFAULT_REGION", "us-east-1")
        mp.setenv("AWS_ENDPOINT_URL", endpoint)
        mp.setenv(settings.CACHE_DIR_ENV, str(tmp_path_factory.mktemp("cache")))
        fs.forget_filesystems()
        upload(sample_root, "lab", "sample")
        yield endpoint
    fs.forget_filesystems()


def _remote_recipe(root: Path, url: str) -> dict:
    return json.loads(json.dumps(demo_recipe_dict(root)).replace(str(root), url))


def _shards(manifest: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((manifest / "shards").iterdir())}


@pytest.fixture(scope="module")
def local_build(sample_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "m"
    recipe = write_recipe(out.parent / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    return out


def test_build_from_s3_is_byte_identical_to_the_local_build(s3, sample_root, local_build, tmp_path):
    out = tmp_path / "m"
    recipe = write_recipe(tmp_path / "r.yaml", _remote_recipe(sample_root, "s3://lab/sample"))
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    assert _shards(out) == _shards(local_build) and len(_shards(out)) > 1
    summary = json.loads((out / "manifest.json").read_text())
    assert summary["recipe"]["sources"][0]["media"] == "s3://lab/sample/EPIC-KITCHENS"


def test_build_from_http_is_byte_identical_to_the_local_build(sample_root, local_build, tmp_path):
    with http_folder(sample_root) as url:
        out = tmp_path / "m"
        recipe = write_recipe(tmp_path / "r.yaml", _remote_recipe(sample_root, url))
        assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    assert _shards(out) == _shards(local_build)


def test_dropped_connections_are_retried_then_recorded(s3, sample_root, monkeypatch, tmp_path):
    host, port = s3.removeprefix("http://").split(":")
    proxy = DroppingProxy((host, int(port)), after=4096)
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", proxy.url)
        monkeypatch.setenv(settings.CACHE_DIR_ENV, str(tmp_path / "cache"))
        fs.forget_filesystems()
        video = "s3://lab/sample/EPIC-KITCHENS/P01/videos/P01_01.MP4"
        expected = (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes()
        proxy.drops = 2  # two responses cut mid-body: the ranged reads ask again
        with fs.open_input(video) as f:
            assert f.read() == expected
        assert proxy.dropped == 2
        proxy.drops = 10**6  # every response cut: an error naming the file, never a short read
        monkeypatch.setenv(settings.RETRIES_ENV, "2")
        with pytest.raises(fs.RemoteReadError, match=r"P01_01\.MP4: bytes 0-"):
            fs.RangeFile(video, len(expected)).readall()
        # a file the build plans from (annotations, metadata): a clean exit 2 naming it
        with pytest.raises(SourceError, match=r"P01_01\.MP4: .*after 2 tries"):
            read_json(video, "")
    finally:
        proxy.close()
        fs.forget_filesystems()


def test_a_read_that_keeps_failing_becomes_an_errors_row(s3, sample_root, tmp_path, monkeypatch):
    from scr_ft.sources.bridge import BridgeSource

    def broken(self, clip, choose):
        raise fs.RemoteReadError(f"s3://lab/sample/bridge/raw/{clip.media_path}/im_0.jpg: bytes 0-10: "
                                     "ConnectionResetError (after 4 tries)")

    monkeypatch.setattr(BridgeSource, "read_frames", broken)
    data = _remote_recipe(sample_root, "s3://lab/sample")
    data["sources"] = data["sources"][:1] + data["sources"][2:]  # EPIC reads fine, Bridge's store keeps failing
    out = tmp_path / "m"
    assert cli(["build-dataset", write_recipe(tmp_path / "r.yaml", data), "--out", out, "--workers", "0",
                "--quiet"]) == 0
    errors = pq.read_table(out / "errors").to_pylist()
    failed = [e for e in errors if e["reason"] == "remote_read"]
    assert failed and all(e["source"] == "bridge_v2" and "after 4 tries" in e["detail"] for e in failed)


def test_path_escape_is_refused_for_remote_roots():
    root = "s3://lab/sample/EPIC-KITCHENS"
    assert clip_path(root, "P01/videos/P01_01.MP4") == f"{root}/P01/videos/P01_01.MP4"
    assert clip_path(root, "P01/../P02/x.MP4") == f"{root}/P02/x.MP4"
    for bad in ("../other/x.MP4", "P01/../../x", "/etc/passwd", "s3://other/x"):
        with pytest.raises(ClipError) as e:
            clip_path(root, bad)
        assert e.value.reason == "path_escape"


def test_media_read_twice_is_cached_and_the_cache_is_bounded(s3, sample_root, tmp_path):
    cache = fs.MediaCache(tmp_path / "c", max_bytes=0)
    url = "s3://lab/sample/EPIC-KITCHENS/P01/videos/P01_01.MP4"
    with cache.open(url) as f:  # first read: ranges, nothing stored
        assert isinstance(f.raw, fs.RangeFile) and f.read(16)
    assert not (tmp_path / "c" / "media").exists()
    cache.max_bytes = 10**9
    with cache.open(url) as f:  # second read: the whole file, kept locally
        assert f.read() == (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes()
    kept = [p for p in (tmp_path / "c" / "media").iterdir() if not p.name.startswith(".")]  # not the digests
    assert len(kept) == 1
    other = "s3://lab/sample/20bn-something-something-v2/" + min(
        p.name for p in (sample_root / "20bn-something-something-v2").iterdir())
    cache.max_bytes = max(kept[0].stat().st_size, 1)  # room for one file: the older one goes
    cache.open(other, count=True).close()
    cache.open(other).close()
    names = [p.name for p in (tmp_path / "c" / "media").iterdir() if not p.name.startswith(".")]
    assert names == [cache.key(other, fs.info(other))]
    assert sorted(p.name for p in (tmp_path / "c" / "media").iterdir() if p.name.startswith(".")) == [
        f".{names[0]}.sha256"]  # the evicted entry's digest went with it


@pytest.fixture
def s3_calls(s3, monkeypatch):
    """Every S3 API call made from now on, as (operation, key or prefix)."""
    client, _ = fs.filesystem("s3://lab")
    calls, original = [], type(client)._call_s3

    async def counted(self, method, *args, **kwargs):
        calls.append((getattr(method, "__name__", str(method)), kwargs.get("Key") or kwargs.get("Prefix")))
        return await original(self, method, *args, **kwargs)

    monkeypatch.setattr(type(client), "_call_s3", counted)
    return calls


def test_a_listed_folder_answers_every_lookup_under_it_there_or_not(s3_calls):
    root = "s3://lab/sample/EPIC-KITCHENS"
    fs.filesystem(root)[0].invalidate_cache()  # s3fs's own listings cache (earlier tests') would answer
    with fs.remembering():
        fs.listed(f"{root}/P01/videos")
        fs.listed(f"{root}/P03/rgb_frames")
        asked = len(s3_calls)
        assert fs.is_file(f"{root}/P01/videos/P01_01.MP4") and fs.info(f"{root}/P01/videos/P01_01.MP4")["size"] > 0
        assert not fs.is_file(f"{root}/P01/videos/P01_99.MP4") and fs.info(f"{root}/P01/videos/P01_99.MP4") is None
        assert fs.is_dir(f"{root}/P03/rgb_frames/P03_03") and not fs.is_file(f"{root}/P03/rgb_frames/P03_03")
        assert not fs.is_dir(f"{root}/P03/rgb_frames/P03_99") and not fs.is_file(f"{root}/P03/rgb_frames/P03_03.tar")
        fs.listed(f"{root}/P01/videos")  # once per span
        assert s3_calls[asked:] == []
        assert fs.is_file(f"{root}/P02/rgb_frames/P02_101.tar") and len(s3_calls) > asked  # not listed: asked
    fs.filesystem(root)[0].invalidate_cache()
    asked = len(s3_calls)
    assert not fs.is_file(f"{root}/P01/videos/P01_99.MP4") and len(s3_calls) > asked  # outside the span: asked
    fs.listed(f"{root}/P01/videos")  # outside a span it lists nothing
    assert fs.is_file(f"{root}/P01/videos/P01_01.MP4")


def _sources(sample_root: Path, kinds: tuple[str, ...]):
    from scr_ft.config.recipe import parse_recipe
    from scr_ft.sources import build_source

    recipe = parse_recipe(_remote_recipe(sample_root, "s3://lab/sample"), "<test>", Path("."), check_paths=False)
    return {cfg.kind: build_source(cfg) for cfg in recipe.sources if cfg.kind in kinds}


def test_a_remote_plan_finds_each_clips_media_so_shards_look_nothing_up(s3_calls, sample_root):
    sources = _sources(sample_root, ("epic_kitchens_100", "bridge_v2"))
    fs.filesystem("s3://lab")[0].invalidate_cache()  # s3fs's own listings cache (earlier tests') would answer
    with fs.remembering():
        epic = list(sources["epic_kitchens_100"].list_clips())
        asked = len(s3_calls)
        bridge = [c for c in sources["bridge_v2"].list_clips() if c.reject is None]
    # raw/, toykitchen1/, then the collection session's whole tree in one listing (not 5 + 4 more)
    assert [key for op, key in s3_calls[asked:] if op == "list_objects_v2"] == [
        "sample/bridge/raw/", "sample/bridge/raw/toykitchen1/", "sample/bridge/raw/toykitchen1/2023-05-01_10-00-00/"]
    kinds = {c.meta["participant_id"]: c.meta["media"][0] for c in epic}
    assert kinds == {"P01": "video", "P02": "tar", "P03": "folder"}
    for clip in bridge:  # the camera folder's listing, made with the plan's walk
        assert clip.meta["images"] == sorted(os.listdir(sample_root / "bridge/raw" / clip.media_path))
    asked = len(s3_calls)
    with fs.remembering():  # a shard: the plan's findings answer every lookup
        for clip in epic:
            kind, path = sources["epic_kitchens_100"]._media(clip)
            assert kind == clip.meta["media"][0] and (kind == "folder" or fs.info(path)["size"] > 0)
    assert s3_calls[asked:] == []
    with fs.remembering():
        frames = sources["bridge_v2"].read_frames(bridge[0], lambda n: [0, n - 1])
    assert len(frames) == 2 and {op for op, _ in s3_calls[asked:]} == {"get_object"}  # no listing: the images only


def test_a_video_deleted_after_the_plan_listed_it_is_missing_media(s3, sample_root, tmp_path, monkeypatch):
    monkeypatch.setenv(settings.CACHE_DIR_ENV, str(tmp_path / "cache"))  # no copy kept from other tests
    source = _sources(sample_root, ("epic_kitchens_100",))["epic_kitchens_100"]
    with fs.remembering():
        clip = next(c for c in source.list_clips() if c.meta["participant_id"] == "P01")
    url = clip.meta["media"][1]
    client, key = fs.filesystem(url)
    client.rm(key)
    try:
        with fs.remembering(), pytest.raises(ClipError) as e:
            source.read_frames(clip, lambda n: [0])
        assert e.value.reason == "missing_media" and "P01_01.MP4" in e.value.detail
    finally:
        client.pipe(key, (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes())
        client.invalidate_cache()


def test_a_seek_back_into_the_last_block_is_served_without_a_request(s3, sample_root):
    import io

    url = "s3://lab/sample/EPIC-KITCHENS/P01/videos/P01_01.MP4"
    expected = (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes()
    raw = fs.RangeFile(url, len(expected))
    with io.BufferedReader(raw, buffer_size=len(expected)) as f:  # one block holds the whole file
        head = f.read(64)
        f.seek(len(expected) - 100)
        tail = f.read()
        f.seek(48)  # a demuxer's jump from the moov at the end back to the mdat
        middle = f.read(1000)
    assert (head, tail, middle) == (expected[:64], expected[-100:], expected[48:1048]) and raw.requests == 1
    raw = fs.RangeFile(url, len(expected))
    with io.BufferedReader(raw, buffer_size=4096) as f:  # blocks of 4 KiB: a jump outside the last one asks
        assert f.read(10) == expected[:10]
        f.seek(len(expected) - 10)
        assert f.read() == expected[-10:]
        f.seek(100)
        assert f.read(4000) == expected[100:4100]
        assert f.read(200) == expected[4100:4300]
    assert raw.requests == 4
    assert fs.RangeFile(url, len(expected)).readall() == expected


def test_a_remote_walk_keeps_the_callers_pruning_and_order(s3, sample_root):
    from scr_ft.sources.base import walk_inside

    def tree(root: str) -> list[tuple[str, list[str], list[str]]]:
        out = []
        for dirpath, dirnames, filenames in walk_inside(root):
            dirnames[:] = [d for d in dirnames if not d.startswith("images")]  # pruned: never listed
            out.append((os.path.relpath(dirpath, root), list(dirnames), sorted(filenames)))
        return out

    local = tree(str(sample_root / "bridge"))
    assert len(local) > 5 and local == tree("s3://lab/sample/bridge")
    assert not any(os.path.basename(d).startswith("images") for d, _, _ in local)


def test_a_tree_named_whole_is_walked_from_one_listing(s3_calls, sample_root):
    from scr_ft.sources.base import walk_inside

    def tree(root: str, **kw) -> list[tuple[str, list[str], list[str]]]:
        keep = lambda folder, dirnames, filenames: [d for d in dirnames if d != "images1"]
        return [(os.path.relpath(d, root), dirs, sorted(files)) for d, dirs, files in walk_inside(root, keep, **kw)]

    def listings(calls) -> int:
        return sum(op == "list_objects_v2" for op, _ in calls)

    root = "s3://lab/sample/bridge/raw"
    fs.filesystem(root)[0].invalidate_cache()  # s3fs's own listings cache (earlier tests') would answer
    by_folder = tree(root)
    folder_listings = listings(s3_calls)
    fs.filesystem(root)[0].invalidate_cache()
    asked = len(s3_calls)
    whole = tree(root, whole=lambda folder: os.path.basename(folder).startswith("traj_group"))
    assert whole == by_folder == tree(str(sample_root / "bridge/raw"))
    in_group = [d for d, _, _ in by_folder if "traj_group" in d]
    groups = [d for d in in_group if os.path.basename(d).startswith("traj_group")]
    assert groups and len(in_group) > 2 * len(groups)
    assert folder_listings == len(by_folder)  # a listing per folder entered, none for a pruned one
    assert listings(s3_calls[asked:]) == len(by_folder) - len(in_group) + len(groups)  # one per group


def test_shards_fetched_ahead_are_built_with_no_request_and_no_client(s3, sample_root, local_build, tmp_path,
                                                                        monkeypatch):
    import pickle

    from scr_ft.config.recipe import parse_recipe
    from scr_ft.pipeline.build import plan_clips
    from scr_ft.pipeline.shard import ShardTask, ShardWork

    monkeypatch.setenv(settings.CACHE_DIR_ENV, str(tmp_path / "cache"))  # nothing cached from other tests
    recipe = parse_recipe(_remote_recipe(sample_root, "s3://lab/sample"), "<test>", Path("."), check_paths=False)
    plan, per, out = plan_clips(recipe), recipe.clips_per_shard, tmp_path / "m"
    (out / "shards").mkdir(parents=True)
    shards = range((len(plan) + per - 1) // per)
    (tmp_path / "plain/shards").mkdir(parents=True)
    plain = ShardWork(recipe, str(tmp_path / "plain"))  # each worker reads for itself
    read_by_workers = [plain(ShardTask(i, plan[i * per:(i + 1) * per])) for i in shards]
    work = ShardWork(recipe, str(out))
    tasks = [work.ahead(ShardTask(i, plan[i * per:(i + 1) * per])) for i in shards]
    assert sum(bool(t.held) for t in tasks) == sum(any(c.reject is None for _, c in t.clips) for t in tasks)
    fs.forget_filesystems()  # a worker: no store client yet, and none may be made
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # nothing answers there
    worker = pickle.loads(pickle.dumps(work))
    stats = [worker(pickle.loads(pickle.dumps(t))) for t in tasks]
    assert fs._client.cache_info().currsize == 0
    assert {p.name: p.read_bytes() for p in (out / "shards").iterdir() if p.suffix == ".parquet"} == \
        {k: v for k, v in _shards(local_build).items() if k.endswith(".parquet")}
    # the versions of the files read, recorded for --resume as when each worker reads for itself
    assert [s.get("versions") for s in stats] == [s.get("versions") for s in read_by_workers]
    assert sum(bool(s.get("versions")) for s in stats) >= 2


def test_fetch_ahead_holds_small_files_and_leaves_the_rest_to_their_readers(s3, sample_root, monkeypatch):
    base = "s3://lab/sample"
    video, webm = f"{base}/EPIC-KITCHENS/P01/videos/P01_01.MP4", f"{base}/20bn-something-something-v2/1001.webm"
    lang = next(iter(sorted((sample_root / "bridge/raw").rglob("lang.txt"))))
    lang_url = f"{base}/bridge/raw/{lang.relative_to(sample_root / 'bridge/raw').as_posix()}"
    tar = f"{base}/EPIC-KITCHENS/P02/rgb_frames/P02_101.tar"
    size = lambda url: (sample_root / url.removeprefix(f"{base}/")).stat().st_size
    monkeypatch.setattr(fs, "RANGE_BYTES", size(tar) - 1)  # the tar is "large": read by ranges, where it is read
    held = fs.fetch_ahead([(video, fs.info(video), True), (webm, None, True), (lang_url, None, False),
                           (tar, fs.info(tar), True), (f"{base}/nothing.webm", None, True),
                           (str(sample_root / "labels/train.json"), None, False)])
    assert sorted(held) == sorted([video, webm, lang_url])
    assert held[video] == (fs.info(video), (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes())
    assert held[webm][0]["size"] == size(webm) and held[lang_url] == (None, lang.read_bytes())
    with fs.remembering(), fs.holding(held):
        with fs.open_input(video) as f:
            assert f.read() == held[video][1]
        assert fs.read_bytes(lang_url) == lang.read_bytes()
        assert fs.info(webm) == held[webm][0]
    assert len(fs.fetch_ahead([(video, fs.info(video), True), (webm, None, True)], budget=size(video))) == 1


def test_read_each_hands_every_error_in_its_place(s3, sample_root):
    base = "s3://lab/sample/bridge/raw"
    lang = sorted(p.relative_to(sample_root / "bridge/raw").as_posix() for p in (sample_root / "bridge/raw").rglob("lang.txt"))
    paths = [f"{base}/{lang[0]}", f"{base}/nothing/lang.txt", f"{base}/{lang[1]}"]
    got = list(fs.read_each(paths))
    assert got[0] == (sample_root / "bridge/raw" / lang[0]).read_bytes()
    assert isinstance(got[1], FileNotFoundError)
    assert got[2] == (sample_root / "bridge/raw" / lang[1]).read_bytes()
    with pytest.raises(FileNotFoundError):
        list(fs.read_many(paths))


@pytest.mark.slow  # three tiny trainings: ~25 s on an idle 2-core machine
def test_train_from_s3_gives_the_same_weights_and_resumes(s3, tmp_path, tiny_model, monkeypatch):
    from safetensors.torch import load_file

    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train
    from tests.conftest import reset_accelerate_state
    from tests.synthetic import write_synthetic_manifest

    manifest = write_synthetic_manifest(tmp_path / "manifest", [8, 8])
    upload(manifest, "lab", "manifests/synth")

    def train(data: str, out: Path, steps: int, resume: str | None = None) -> dict:
        cfg = TrainConfig(data=data, pretrained=str(tiny_model), output_dir=str(out), cpu=True, gpus=1,
                          batch_size=4, resolution=64, num_workers=0, checkpoint_every=1, log_every=1,
                          report_to="none", max_steps=steps, learning_rate=1e-3, resume=resume)
        try:
            assert run_train(cfg) == 0
        finally:
            reset_accelerate_state()
        return load_file(str(out / f"checkpoint-{steps}" / "unet" / "diffusion_pytorch_model.safetensors"))

    local = train(str(manifest), tmp_path / "local", 2)
    url = "s3://lab/manifests/synth"
    train(url, tmp_path / "s3run", 1)
    resumed = train(url, tmp_path / "s3run", 2, resume="latest")  # from the local shard cache, as left
    assert resumed.keys() == local.keys()
    assert all((resumed[k] == local[k]).all() for k in local)
    # a shard changed in the bucket after it was cached: refused by its sha256, not trained on
    cache = next((Path(os.environ[settings.CACHE_DIR_ENV]) / "manifests").iterdir())
    shutil.copy(cache / "shards" / "shard-00001.parquet", tmp_path / "x.parquet")
    (tmp_path / "x.parquet").write_bytes(b"PAR1" + (tmp_path / "x.parquet").read_bytes()[4:-8] + b"\0" * 4 + b"PAR1")
    import boto3

    boto3.client("s3").upload_file(str(tmp_path / "x.parquet"), "lab", "manifests/synth/shards/shard-00001.parquet")
    (cache / "shards" / "shard-00001.parquet").unlink()
    from scr_ft.train.rows import local_manifest

    with pytest.raises(ManifestError, match="shard-00001.parquet: sha256 differs"):
        local_manifest(url)


def test_every_range_of_an_s3_object_is_of_the_version_first_seen(s3, sample_root):
    """S3 ranges carry If-Match with the ETag first seen: an object rewritten between two ranged
    reads of one open is refused (RemoteChanged), never read on as another version."""
    import boto3

    url = "s3://lab/sample/EPIC-KITCHENS/P01/videos/P01_01.MP4"
    fs.forget_filesystems()
    found = fs.info(url)
    f = fs.RangeFile(url, found["size"], etag=fs.etag_of(found))
    first = f.read(1000)
    assert first == (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes()[:1000]
    client = boto3.client("s3", endpoint_url=s3)
    body = client.get_object(Bucket="lab", Key="sample/EPIC-KITCHENS/P01/videos/P01_01.MP4")["Body"].read()
    try:
        client.put_object(Bucket="lab", Key="sample/EPIC-KITCHENS/P01/videos/P01_01.MP4", Body=body[::-1])
        with pytest.raises(fs.RemoteChanged, match="changed since it was first read"):
            f.read(1000)
    finally:
        client.put_object(Bucket="lab", Key="sample/EPIC-KITCHENS/P01/videos/P01_01.MP4", Body=body)
        fs.forget_filesystems()
