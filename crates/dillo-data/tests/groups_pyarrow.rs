//! pyarrow (and pandas) read a candidate-groups folder: one row per candidate, the documented columns, the
//! fixed-size lists. `make test` sets DILLO_PYTHON to the set-up's venv; without it this test fails
//! and says how to run it.
use dillo_data::groups::{documented_columns, CandidateRow, GroupsDir, GroupsInfo, GROUPS_FORMAT};

#[test]
fn pyarrow_reads_candidate_groups() {
    let python = std::env::var_os("DILLO_PYTHON")
        .filter(|p| std::path::Path::new(p).exists())
        .expect("DILLO_PYTHON must name a Python with pyarrow and pandas: run `make test` (scripts/setup.sh makes the venv)");
    let dir = tempfile::tempdir().unwrap();
    let info = GroupsInfo {
        format: GROUPS_FORMAT.into(),
        task: "drawer-open-v3".into(),
        latent_dim: 3,
        chunk_dim: 4,
        units: 1,
        episodes_per_unit: 1,
        config: serde_json::json!({}),
        columns: documented_columns(),
    };
    let g = GroupsDir::create_or_resume(dir.path(), info).unwrap();
    let rows: Vec<CandidateRow> = (0..2)
        .map(|c| CandidateRow {
            episode_id: 2,
            decision_index: 7,
            env_step: 35,
            task: "drawer-open-v3".into(),
            variant_index: 4,
            candidate: c,
            latent: vec![0.5, 1.0, -1.0],
            chunk: vec![c as f32; 4],
            successes: c,
            finishes: 2,
            q: c as f64 / 2.0,
            mean_steps_to_success: (c > 0).then_some(40.0),
            positive: c == 1,
        })
        .collect();
    g.write_unit(0, &rows).unwrap();
    let script = "import sys, json, pyarrow.dataset as ds\n\
        t = ds.dataset(sys.argv[1] + '/groups', format='parquet').to_table()\n\
        assert t.num_rows == 2, t.num_rows\n\
        cols = [c[0] for c in json.load(open(sys.argv[1] + '/meta/info.json'))['columns']]\n\
        assert t.schema.names == cols, (t.schema.names, cols)\n\
        assert t.column('chunk').type.list_size == 4\n\
        r = t.to_pylist()\n\
        assert r[1]['q'] == 0.5 and r[1]['group_id'] == (2 << 16 | 7) and r[0]['mean_steps_to_success'] is None\n\
        import pandas as pd\n\
        df = pd.read_parquet(sys.argv[1] + '/groups')\n\
        assert df['q'].tolist() == [0.0, 0.5] and list(df['chunk'].iloc[1]) == [1.0] * 4\n\
        print('pyarrow ok', t.num_rows)\n";
    let out = std::process::Command::new(python)
        .arg("-c")
        .arg(script)
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("pyarrow ok 2"));
}
