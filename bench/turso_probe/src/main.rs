// Several processes inserting into and reading one Turso database with the experimental multiprocess WAL,
// as cubecl's kernel cache does; each process exits without closing (as a process whose database lives in a
// static does). Prints the slowest statement and the failures.
use std::time::{Duration, Instant};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (db, id, n, pause_ms): (String, u64, u64, u64) = (a[1].clone(), a[2].parse().unwrap(), a[3].parse().unwrap(), a[4].parse().unwrap());
    futures_lite::future::block_on(async move {
        let t0 = Instant::now();
        let database = turso::Builder::new_local(&db).experimental_multiprocess_wal(true).build().await.expect("open");
        let conn = database.connect().expect("connect");
        conn.busy_timeout(Duration::from_secs(5)).unwrap();
        let _ = conn.pragma_query("synchronous = NORMAL", |_| Ok(()));
        let open_s = t0.elapsed().as_secs_f64();
        let _ = conn.execute("CREATE TABLE IF NOT EXISTS kv (k TEXT PRIMARY KEY, v BLOB)", ()).await;
        let (mut worst, mut fails, mut total) = (0.0f64, 0u64, 0.0f64);
        let blob = vec![7u8; 20_000];
        for i in 0..n {
            let t = Instant::now();
            let key = format!("{id}-{i}");
            let r = conn.execute("INSERT OR IGNORE INTO kv (k, v) VALUES (?1, ?2)", (key.as_str(), blob.clone())).await;
            if r.is_err() { fails += 1; if fails < 3 { eprintln!("{id}: insert {i}: {:?}", r.err()); } }
            let other = format!("{}-{}", (id + 1) % 6, i / 2);
            let q = conn.query("SELECT v FROM kv WHERE k = ?1", (other.as_str(),)).await;
            if let Ok(mut rows) = q { let _ = rows.next().await; } else { fails += 1; }
            let dt = t.elapsed().as_secs_f64();
            worst = worst.max(dt); total += dt;
            std::thread::sleep(Duration::from_millis(pause_ms));
        }
        println!("proc {id} (pid {}): open {open_s:.3} s, {n} insert+read pairs, mean {:.4} s, worst {worst:.3} s, failures {fails}, wall {:.2} s",
            std::process::id(), total / n as f64, t0.elapsed().as_secs_f64());
        std::process::exit(0); // no close, as a static database is never dropped
    });
}
