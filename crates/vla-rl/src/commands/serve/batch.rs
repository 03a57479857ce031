//! Dynamic batching: requests that arrive within a short window of the first are answered by
//! one forward pass. The window opens when a request finds the model idle, closes after
//! `window` or at `max_batch` requests, whichever comes first; requests arriving while a batch
//! runs wait for the next one (so under load batches fill without waiting out the window).

use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Copy)]
pub struct BatchPolicy {
    pub window: Duration,
    pub max_batch: usize,
}

/// The next batch: blocks for its first job, then takes what arrives within the window, up to
/// `max_batch`. `None`: every sender is gone (the server is shutting down).
pub fn next_batch<T>(rx: &Receiver<T>, policy: BatchPolicy) -> Option<Vec<T>> {
    let first = rx.recv().ok()?;
    let mut batch = vec![first];
    let deadline = Instant::now() + policy.window;
    while batch.len() < policy.max_batch.max(1) {
        // Jobs already queued are taken at once, even after the deadline.
        match rx.try_recv() {
            Ok(job) => {
                batch.push(job);
                continue;
            }
            Err(std::sync::mpsc::TryRecvError::Disconnected) => break,
            Err(std::sync::mpsc::TryRecvError::Empty) => {}
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        match rx.recv_timeout(left) {
            Ok(job) => batch.push(job),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    Some(batch)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc::channel;

    #[test]
    fn a_batch_takes_what_is_queued_up_to_the_maximum_then_waits_at_most_the_window() {
        let (tx, rx) = channel();
        for i in 0..5 {
            tx.send(i).unwrap();
        }
        let policy = BatchPolicy { window: Duration::from_millis(20), max_batch: 3 };
        assert_eq!(next_batch(&rx, policy), Some(vec![0, 1, 2]));
        let t = Instant::now();
        assert_eq!(next_batch(&rx, policy), Some(vec![3, 4]));
        let waited = t.elapsed();
        assert!(waited >= Duration::from_millis(20) && waited < Duration::from_millis(500), "{waited:?}");
        // A job sent within the window joins the batch.
        let sender = std::thread::spawn(move || {
            tx.send(5).unwrap();
            std::thread::sleep(Duration::from_millis(5));
            tx.send(6).unwrap();
        });
        let policy = BatchPolicy { window: Duration::from_millis(200), max_batch: 2 };
        assert_eq!(next_batch(&rx, policy), Some(vec![5, 6]));
        sender.join().unwrap();
        assert_eq!(next_batch(&rx, policy), None, "all senders gone");
    }
}
