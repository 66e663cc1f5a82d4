# Where every file the adapters read is published: data, not code (hosts move; a user
# file given with --catalog overrides or extends an entry by its id, same schema).
# Facts from ../shared/spec/acquisition.md; each entry says where it was seen. Sizes and
# checksums are only those published (tensorflow-datasets url_checksums, LAVIS, the hub's
# LFS oids); null where none was found. Paths are relative to the sources root and assume
# each source's default folder (`folder`); `tio-data sources check` rebases them onto the
# recipe's `path` / `images`.
version: 1

sources:
  coco:
    title: COCO 2014 / 2017 images and instance annotations
    folder: coco
    adapter: coco_instances
    licence: annotations CC BY 4.0 (COCO Consortium); images under Flickr's terms of use
    terms: https://cocodataset.org/#termsofuse
    default_layout: official
    seen_at:
      - 'acquisition.md "COCO"'
    notes: >-
      The images of GuessWhat?!, RefCOCO*, VisDial train and LLaVA. The same files are on a
      public bucket (gs://images.cocodataset.org/{split}) that needs no account.

  guesswhat:
    title: GuessWhat?!
    folder: guesswhat
    adapter: guesswhat
    images: [coco/train2014.zip, coco/val2014.zip]
    licence: CC BY 4.0 (GuessWhatGame/guesswhat README)
    default_layout: official
    seen_at:
      - 'acquisition.md "GuessWhat?!"'
      - 'GuessWhatGame/guesswhat README'
    notes: The README asks users to check md5 sums but lists none.

  invig:
    title: InViG
    folder: invig
    adapter: invig
    images: [openimages/images]
    licence: Apache-2.0 (hub card of jxu124/invig); images are OpenImages images
    default_layout: hub
    seen_at:
      - 'acquisition.md "InViG"'
    notes: >-
      ZhangHanbo/invig-dataset points only to the hub copy. The current hub revision embeds
      the images (no OpenImages download needed); TiO trained on an earlier text-only
      revision (image_path + global_image_id), whose images come from OpenImages.

  refcoco:
    title: RefCOCO (UNC splits)
    folder: refcoco/refcoco
    adapter: refcoco
    when: {folder: refcoco}
    images: [coco/train2014.zip]
    licence: research use (lichengunc/refer); annotations on COCO images
    default_layout: hub
    seen_at:
      - 'acquisition.md "RefCOCO, RefCOCO+, RefCOCOg"'
    notes: >-
      The refer server (bvisionweb1.cs.unc.edu) is broken, as its own README says: the hub
      copies are the route that works; web-archive snapshots of the zips exist.

  refcocoplus:
    title: RefCOCO+
    folder: refcoco/refcoco+
    adapter: refcoco
    when: {folder: refcoco+}
    images: [coco/train2014.zip]
    licence: research use (lichengunc/refer); annotations on COCO images
    default_layout: hub
    seen_at:
      - 'acquisition.md "RefCOCO, RefCOCO+, RefCOCOg"'

  refcocog:
    title: RefCOCOg
    folder: refcoco/refcocog
    adapter: refcoco
    when: {folder: refcocog}
    images: [coco/train2014.zip]
    licence: research use (lichengunc/refer); annotations on COCO images
    default_layout: hub
    seen_at:
      - 'acquisition.md "RefCOCO, RefCOCO+, RefCOCOg"'

  visdial:
    title: VisDial v1.0
    folder: visdial
    adapter: visdial
    images: [coco/train2014.zip, coco/val2014.zip]
    licence: CC BY 4.0 (visualdialog.org); train images COCO's
    default_layout: official
    seen_at:
      - 'acquisition.md "VisDial v1.0"'
      - 'tfds url_checksums/visual_dialog.txt'
    notes: >-
      A hub copy jxu124/visdial (parquet) exists; the adapter reads the official JSON files.

  llava_instruct_150k:
    title: LLaVA-Instruct-150K, llava_instruct_150k.json
    folder: llava
    adapter: llava
    when: {option.file: llava_instruct_150k}
    images: [coco/train2017.zip]
    licence: >-
      CC BY 4.0 and OpenAI's terms (hub card; CC BY-NC 4.0 before commit 9d451dc; LLaVA's
      GitHub README still says CC BY-NC 4.0, research use only)
    default_layout: hub
    seen_at:
      - 'acquisition.md "LLaVA-Instruct-150K"'

  llava_conversation_58k:
    title: LLaVA-Instruct-150K, conversation_58k.json
    folder: llava
    adapter: llava
    when: {option.file: conversation_58k}
    images: [coco/train2017.zip]
    licence: CC BY 4.0 and OpenAI's terms (hub card; see llava_instruct_150k)
    default_layout: hub
    seen_at:
      - 'acquisition.md "LLaVA-Instruct-150K"'

  llava_complex_reasoning_77k:
    title: LLaVA-Instruct-150K, complex_reasoning_77k.json
    folder: llava
    adapter: llava
    when: {option.file: complex_reasoning_77k}
    images: [coco/train2017.zip]
    licence: CC BY 4.0 and OpenAI's terms (hub card; see llava_instruct_150k)
    default_layout: hub
    seen_at:
      - 'acquisition.md "LLaVA-Instruct-150K"'

  llava_detail_23k:
    title: LLaVA-Instruct-150K, detail_23k.json
    folder: llava
    adapter: llava
    when: {option.file: detail_23k}
    images: [coco/train2017.zip]
    licence: CC BY 4.0 and OpenAI's terms (hub card; see llava_instruct_150k)
    default_layout: hub
    seen_at:
      - 'acquisition.md "LLaVA-Instruct-150K"'

  cc_sbu_align:
    title: MiniGPT-4 stage-2 alignment data (cc_sbu_align)
    folder: cc_sbu_align
    adapter: cc_sbu_align
    licence: not stated by MiniGPT-4 (images from Conceptual Captions / SBU, their terms)
    default_layout: official
    seen_at:
      - 'acquisition.md "cc_sbu_align"'
      - 'Vision-CAIR/MiniGPT-4 dataset/README_2_STAGE.md'
    notes: >-
      The hub copy Vision-CAIR/cc_sbu_align appears to hold only about 99 of the ~3,500
      images: not treated as complete.

  openimages:
    title: OpenImages V6 boxes (TiO's detection subset)
    folder: openimages
    adapter: openimages
    images: [openimages/images]
    licence: annotations CC BY 4.0 (Google); images listed as CC BY 2.0, to be verified per image
    terms: https://storage.googleapis.com/openimages/web/factsfigures.html
    default_layout: official
    seen_at:
      - 'acquisition.md "OpenImages"'
    notes: >-
      Only the images a recipe references are fetched from the public bucket (TiO's ~28K
      detection images and InViG's), not the 561 GB whole.

  tio_evaluation_images:
    title: TiO's list of evaluation image ids (attachments/test_images.json)
    folder: tio
    licence: as jxu124/TiO
    default_layout: official
    seen_at:
      - 'acquisition.md "TiO''s evaluation-image list"'
    notes: >-
      Optional: a recipe's exclude_image_ids (or --exclude-images) may name it; tio-data
      computes its own list from the recipe's evaluation splits.

entries:
  # ---------------------------------------------------------------- COCO
  - id: coco/train2014.zip
    source: coco
    path: coco/train2014.zip
    origin: {type: http, urls: ["http://images.cocodataset.org/zips/train2014.zip"]}
    bytes: 13510573713
    sha256: ede4087e640bddba550e090eae701092534b554b42b05ac33f0300b984b31775
    md5: 0da8c0bd3d6becc4dcb32757491aca88
    archive: {format: zip, provides: [coco/train2014/]}
    seen_at:
      - 'tfds url_checksums/coco2014.txt'
      - 'LAVIS download_coco.py'
  - id: coco/val2014.zip
    source: coco
    path: coco/val2014.zip
    origin: {type: http, urls: ["http://images.cocodataset.org/zips/val2014.zip"]}
    bytes: 6645013297
    sha256: fe9be816052049c34717e077d9e34aa60814a55679f804cd043e3cbee3b9fde0
    md5: a3d79f5ed8d289b7a7554ce06a5782b3
    archive: {format: zip, provides: [coco/val2014/]}
    seen_at:
      - 'tfds url_checksums/coco2014.txt'
      - 'LAVIS download_coco.py'
  - id: coco/train2017.zip
    source: coco
    path: coco/train2017.zip
    origin: {type: http, urls: ["http://images.cocodataset.org/zips/train2017.zip"]}
    bytes: 19336861798
    sha256: 69a8bb58ea5f8f99d24875f21416de2e9ded3178e903f1f7603e283b9e06d929
    archive: {format: zip, provides: [coco/train2017/]}
    seen_at:
      - 'tfds url_checksums/coco2017.txt'
  - id: coco/annotations_trainval2014.zip
    source: coco
    path: coco/annotations_trainval2014.zip
    origin:
      type: http
      urls: ["http://images.cocodataset.org/annotations/annotations_trainval2014.zip"]
    bytes: 252872794
    sha256: 031296bbc80c45a1d1f76bf9a90ead27e94e99ec629208449507a4917a3bf009
    archive: {format: zip, provides: [coco/annotations/instances_train2014.json]}
    seen_at:
      - 'tfds url_checksums/coco2014.txt'
  - id: coco/annotations_trainval2017.zip
    source: coco
    layout: official-2017
    path: coco/annotations_trainval2017.zip
    origin:
      type: http
      urls: ["http://images.cocodataset.org/annotations/annotations_trainval2017.zip"]
    bytes: 252907541
    sha256: 113a836d90195ee1f884e704da6304dfaaecff1f023f49b6ca93c4aaae470268
    archive: {format: zip, provides: [coco/annotations/instances_train2017.json]}
    seen_at:
      - 'tfds url_checksums/coco2017.txt'

  # ---------------------------------------------------------------- GuessWhat?!
  - id: guesswhat/guesswhat.train.jsonl.gz
    source: guesswhat
    path: guesswhat/guesswhat.train.jsonl.gz
    origin:
      type: http
      urls:
        - https://florian-strub.com/guesswhat.train.jsonl.gz
        - https://s3-us-west-2.amazonaws.com/guess-what/guesswhat.train.jsonl.gz
    seen_at:
      - 'GuessWhatGame/guesswhat README (since 2020; the S3 URL is the older one)'
  - id: guesswhat/guesswhat.valid.jsonl.gz
    source: guesswhat
    path: guesswhat/guesswhat.valid.jsonl.gz
    origin:
      type: http
      urls:
        - https://florian-strub.com//guesswhat.valid.jsonl.gz
        - https://s3-us-west-2.amazonaws.com/guess-what/guesswhat.valid.jsonl.gz
    seen_at:
      - 'GuessWhatGame/guesswhat README (published with a double slash)'
  - id: guesswhat/guesswhat.test.jsonl.gz
    source: guesswhat
    path: guesswhat/guesswhat.test.jsonl.gz
    origin:
      type: http
      urls:
        - https://florian-strub.com//guesswhat.test.jsonl.gz
        - https://s3-us-west-2.amazonaws.com/guess-what/guesswhat.test.jsonl.gz
    seen_at:
      - 'GuessWhatGame/guesswhat README (published with a double slash)'
  - id: guesswhat/hub
    source: guesswhat
    layout: hub
    path: guesswhat/data/
    origin: {type: hub, repo: jxu124/guesswhat, files: "data/*.parquet"}
    seen_at:
      - 'acquisition.md "GuessWhat?!" (train 92,136 / validation 19,665 / test 19,593 rows)'
    notes: later revisions embed images; pin the revision you use with --catalog
  - id: guesswhat/save_to_disk
    source: guesswhat
    layout: save_to_disk
    path: guesswhat/dataset_dict.json
    origin:
      type: manual
      instruction: >-
        TiO's cache layout: python -c "import datasets;
        datasets.load_dataset('jxu124/guesswhat').save_to_disk('SOURCES/guesswhat')"
    seen_at:
      - 'jxu124/TiO config/training.yml (dev branch) loads it with datasets.load_from_disk'

  # ---------------------------------------------------------------- InViG
  - id: invig/hub
    source: invig
    layout: hub
    path: invig/data/
    origin: {type: hub, repo: jxu124/invig, files: "data/*.parquet"}
    approx_bytes: 865000000
    seen_at:
      - 'acquisition.md "InViG" (current revision, images embedded, about 865 MB)'
    notes: >-
      TiO trained on the earlier text-only revision (18,104 / 998 / 1,998 rows, with
      image_path): pin it with --catalog to read OpenImages images instead of embedded ones
  - id: invig/save_to_disk
    source: invig
    layout: save_to_disk
    path: invig/dataset_dict.json
    origin:
      type: manual
      instruction: >-
        TiO's cache layout: python -c "import datasets;
        datasets.load_dataset('jxu124/invig').save_to_disk('SOURCES/invig')"
    seen_at:
      - 'jxu124/TiO config/training.yml (dev branch) loads it with datasets.load_from_disk'

  # ---------------------------------------------------------------- RefCOCO family
  - id: refcoco/refcoco.zip
    source: refcoco
    layout: official
    path: refcoco/refcoco.zip
    origin:
      type: http
      urls:
        - https://bvisionweb1.cs.unc.edu/licheng/referit/data/refcoco.zip
        - https://web.archive.org/web/20220413011718/https://bvisionweb1.cs.unc.edu/licheng/referit/data/refcoco.zip
    archive:
      format: zip
      provides: [refcoco/refcoco/instances.json, refcoco/refcoco/refs(unc).p]
    seen_at:
      - 'lichengunc/refer README (says the server is broken)'
      - 'web-archive snapshot'
  - id: refcoco/refcoco+.zip
    source: refcocoplus
    layout: official
    path: refcoco/refcoco+.zip
    origin:
      type: http
      urls: ["https://bvisionweb1.cs.unc.edu/licheng/referit/data/refcoco+.zip"]
    archive:
      format: zip
      provides: [refcoco/refcoco+/instances.json, refcoco/refcoco+/refs(unc).p]
    seen_at:
      - 'lichengunc/refer README (says the server is broken)'
  - id: refcoco/refcocog.zip
    source: refcocog
    layout: official
    path: refcoco/refcocog.zip
    origin:
      type: http
      urls: ["https://bvisionweb1.cs.unc.edu/licheng/referit/data/refcocog.zip"]
    archive:
      format: zip
      provides: [refcoco/refcocog/instances.json, refcoco/refcocog/refs(umd).p]
    seen_at:
      - 'lichengunc/refer README (says the server is broken); holds refs(google).p too'
  - id: refcoco/hub
    source: refcoco
    layout: hub
    path: refcoco/refcoco/data/
    origin: {type: hub, repo: jxu124/refcoco, files: "data/*.parquet"}
    seen_at:
      - 'acquisition.md (train 42,404 / validation 3,811 / test 1,975 / testB 1,810)'
    notes: one stored revision had two test-* files; pin a revision
  - id: refcocoplus/hub
    source: refcocoplus
    layout: hub
    path: refcoco/refcoco+/data/
    origin: {type: hub, repo: jxu124/refcocoplus, files: "data/*.parquet"}
    seen_at:
      - 'acquisition.md (42,278 / 3,805 / 1,975 / 1,798 rows)'
  - id: refcocog/hub
    source: refcocog
    layout: hub
    path: refcoco/refcocog/data/
    origin: {type: hub, repo: jxu124/refcocog, files: "data/*.parquet"}
    seen_at:
      - 'acquisition.md (42,226 / 2,573 / 5,023 rows)'
  - id: refcoco/save_to_disk
    source: refcoco
    layout: save_to_disk
    path: refcoco/refcoco/dataset_dict.json
    origin:
      type: manual
      instruction: >-
        TiO's cache layout: python -c "import datasets;
        datasets.load_dataset('jxu124/refcoco').save_to_disk('SOURCES/refcoco/refcoco')"
    seen_at:
      - 'jxu124/TiO config/training.yml (dev branch) loads it with datasets.load_from_disk'

  # ---------------------------------------------------------------- VisDial
  - id: visdial/visdial_1.0_train.zip
    source: visdial
    path: visdial/visdial_1.0_train.zip
    origin:
      type: http
      urls: ["https://dl.dropboxusercontent.com/s/ix8keeudqrd8hn8/visdial_1.0_train.zip"]
    bytes: 371044056
    sha256: 82975c7d5dd837c4de3680527dbf87f57476029961a85a0a3cd5ada80e86a718
    archive: {format: zip, provides: [visdial/visdial_1.0_train.json]}
    seen_at:
      - 'tfds url_checksums/visual_dialog.txt'
  - id: visdial/visdial_1.0_val.zip
    source: visdial
    path: visdial/visdial_1.0_val.zip
    origin:
      type: http
      urls: ["https://dl.dropboxusercontent.com/s/ibs3a0zhw74zisc/visdial_1.0_val.zip"]
    bytes: 5905232
    sha256: 28b4d63521adb6bb2fa190cd0ecd256df56eaf14c61262349cb249f5a0e1756f
    archive: {format: zip, provides: [visdial/visdial_1.0_val.json]}
    seen_at:
      - 'tfds url_checksums/visual_dialog.txt'
  - id: visdial/visdial_1.0_test.zip
    source: visdial
    path: visdial/visdial_1.0_test.zip
    origin:
      type: http
      urls: ["https://dl.dropboxusercontent.com/s/o7mucbre2zm7i5n/visdial_1.0_test.zip"]
    bytes: 3292040
    sha256: 8f7688b3c63e63250535714ac06ea0bc06d6908c14776aba11c7288f1e16c966
    archive: {format: zip, provides: [visdial/visdial_1.0_test.json]}
    seen_at:
      - 'tfds url_checksums/visual_dialog.txt'
  - id: visdial/VisualDialog_val2018.zip
    source: visdial
    path: visdial/images/VisualDialog_val2018.zip
    origin:
      type: http
      urls: ["https://dl.dropboxusercontent.com/s/twmtutniktom7tu/VisualDialog_val2018.zip"]
    bytes: 331430399
    sha256: bc0a5a0483fca19d5394ba5f1b280678ae32dbc1842692f2593b2b8d2467cae1
    archive: {format: zip, provides: [visdial/images/VisualDialog_val2018/]}
    seen_at:
      - 'tfds url_checksums/visual_dialog.txt'
    notes: unzipped at visdial/ (visdial/VisualDialog_val2018/) it is read there as well
  - id: visdial/VisualDialog_test2018.zip
    source: visdial
    path: visdial/images/VisualDialog_test2018.zip
    origin:
      type: http
      urls: ["https://dl.dropboxusercontent.com/s/mwlrg31hx0430mt/VisualDialog_test2018.zip"]
    bytes: 1285499338
    sha256: 57f9ef80026f36b0a69e5c46031361f7f1754e6f44fd81e3b0a52643f2653e94
    archive: {format: zip, provides: [visdial/images/VisualDialog_test2018/]}
    seen_at:
      - 'tfds url_checksums/visual_dialog.txt'
    notes: unzipped at visdial/ (visdial/VisualDialog_test2018/) it is read there as well

  # ---------------------------------------------------------------- LLaVA
  - id: llava/llava_instruct_150k.json
    source: llava_instruct_150k
    layout: hub
    path: llava/llava_instruct_150k.json
    origin:
      type: hub
      repo: liuhaotian/LLaVA-Instruct-150K
      revision: 9923e2a62815b77116265bc0b8271383d42100fd
      files: llava_instruct_150k.json
    bytes: 228941895
    sha256: 6b68bc5ca2bfd8a71119af0e8454929668ccda6a334955ccc95d114fc8d082fa
    seen_at:
      - 'hub LFS oid; 228'
      - '941'
      - '895 bytes in two independent scripts'
  - id: llava/conversation_58k.json
    source: llava_conversation_58k
    layout: hub
    path: llava/conversation_58k.json
    origin:
      type: hub
      repo: liuhaotian/LLaVA-Instruct-150K
      revision: 9923e2a62815b77116265bc0b8271383d42100fd
      files: conversation_58k.json
    approx_bytes: 126000000
    sha256: b5593f0d7d4215fb5e2597060dd8335c72518c55cf97e8cd5edf9912a6e3e1b2
    seen_at:
      - 'hub page (126 MB); LFS oid seen on copies only'
  - id: llava/complex_reasoning_77k.json
    source: llava_complex_reasoning_77k
    layout: hub
    path: llava/complex_reasoning_77k.json
    origin:
      type: hub
      repo: liuhaotian/LLaVA-Instruct-150K
      revision: 9923e2a62815b77116265bc0b8271383d42100fd
      files: complex_reasoning_77k.json
    approx_bytes: 79600000
    sha256: e7965bd54bb60fcff16fcfd2448cedfce5730a59652d15c08c012a77752548ca
    seen_at:
      - 'hub page (79.6 MB) and LFS oid'
  - id: llava/detail_23k.json
    source: llava_detail_23k
    layout: hub
    path: llava/detail_23k.json
    origin:
      type: hub
      repo: liuhaotian/LLaVA-Instruct-150K
      revision: 9923e2a62815b77116265bc0b8271383d42100fd
      files: detail_23k.json
    approx_bytes: 20500000
    sha256: e6e0ab72875de62410ed0b85e619efc8ebbb2f1469a110648009d49105ac01c0
    seen_at:
      - 'hub page (20.5 MB); LFS oid seen on copies only'

  # ---------------------------------------------------------------- cc_sbu_align
  - id: cc_sbu_align/cc_sbu_align.zip
    source: cc_sbu_align
    path: cc_sbu_align.zip
    origin:
      type: manual
      url: https://github.com/Vision-CAIR/MiniGPT-4
      instruction: >-
        Open the Google Drive link in MiniGPT-4's dataset/README_2_STAGE.md (a "view" page,
        no direct URL), download the archive and unzip it in the sources folder: it holds
        cc_sbu_align/filter_cap.json and cc_sbu_align/image/; then run tio-data sources check
    archive: {format: zip, provides: [cc_sbu_align/filter_cap.json, cc_sbu_align/image/]}
    seen_at:
      - 'Vision-CAIR/MiniGPT-4 dataset/README_2_STAGE.md (about 3,500 pairs)'

  # ---------------------------------------------------------------- OpenImages
  - id: openimages/oidv6-train-annotations-bbox.csv
    source: openimages
    path: openimages/oidv6-train-annotations-bbox.csv
    origin:
      type: http
      urls: ["https://storage.googleapis.com/openimages/v6/oidv6-train-annotations-bbox.csv"]
    approx_bytes: 2100000000
    seen_at:
      - 'FiftyOne''s OpenImages loader (about 2.1 GB); no checksum published'
  - id: openimages/validation-annotations-bbox.csv
    source: openimages
    path: openimages/validation-annotations-bbox.csv
    origin:
      type: http
      urls: ["https://storage.googleapis.com/openimages/v5/validation-annotations-bbox.csv"]
    seen_at:
      - 'FiftyOne''s OpenImages loader; no size or checksum published'
  - id: openimages/test-annotations-bbox.csv
    source: openimages
    path: openimages/test-annotations-bbox.csv
    origin:
      type: http
      urls: ["https://storage.googleapis.com/openimages/v5/test-annotations-bbox.csv"]
    seen_at:
      - 'FiftyOne''s OpenImages loader; no size or checksum published'
  - id: openimages/class-descriptions-boxable.csv
    source: openimages
    path: openimages/class-descriptions-boxable.csv
    origin:
      type: http
      urls: ["https://storage.googleapis.com/openimages/v5/class-descriptions-boxable.csv"]
    bytes: 12011
    sha256: 2fa47fb1b87e71c90b9fbee2dc1184eb8c59601bb811ea4424b200653cedff8e
    md5: 9846fd22fd2e68b45e3f3810a4c2a32a
    seen_at:
      - 'two independent copies record it; the file is in shared/real-samples/openimages'
    notes: headerless LabelName,DisplayName with CRLF line ends (V4-V6)
  - id: openimages/images
    source: openimages
    path: openimages/
    origin:
      type: bucket
      bucket: open-images-dataset
      key: "{split}/{ImageID}.jpg"
      anonymous: true
    selected: true
    provides: [openimages/train/, openimages/validation/, openimages/test/]
    seen_at:
      - 'OpenImages downloader.py and FiftyOne (unsigned S3 requests)'
    notes: >-
      Only the images the recipe references (the detection task's image_ids, InViG's images);
      at most 1024 px on the long side there

  # ---------------------------------------------------------------- TiO
  - id: tio/test_images.json
    source: tio_evaluation_images
    path: tio/test_images.json
    origin:
      type: http
      urls: ["https://raw.githubusercontent.com/jxu124/TiO/old_version/attachments/test_images.json"]
    bytes: 473834
    sha256: 9cf91914f8c6c6332b4f71402a89e4204701998365be9b6307f4c5ed2b3be2f5
    seen_at:
      - 'jxu124/TiO attachments/test_images.json on the old_version and dev branches'
    notes: 29,827 ids (27,840 coco.*, 1,987 openimages.*)
