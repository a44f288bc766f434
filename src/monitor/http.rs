//! The monitor's page: one small HTML page (uPlot, shipped in the binary,
//! no CDN) fed by server-sent events, served by axum on its own thread
//! with a single-threaded tokio runtime. A new page first gets the run so
//! far (the last [`HISTORY`] updates), then each update as it comes.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse};
use axum::routing::get;
use tokio::sync::broadcast;
use tokio_stream::StreamExt as _;
use tokio_stream::wrappers::BroadcastStream;

use super::MonitorError;

const PAGE: &str = include_str!("../../assets/monitor/index.html");
const UPLOT_JS: &str = include_str!("../../assets/monitor/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../../assets/monitor/uPlot.min.css");

/// Updates a page that opens late gets first (at 40 per second: 5 min).
pub const HISTORY: usize = 12_000;

#[derive(Clone)]
struct Shared {
    tx: broadcast::Sender<Arc<str>>,
    history: Arc<Mutex<VecDeque<Arc<str>>>>,
    clients: Arc<Mutex<u64>>,
}

/// The running server: [`PageServer::publish`] hands it one update.
pub struct PageServer {
    shared: Shared,
    pub addr: SocketAddr,
    _thread: std::thread::JoinHandle<()>,
}

impl PageServer {
    /// Binds `addr` and serves on a thread of its own.
    pub fn start(addr: SocketAddr) -> Result<Self, MonitorError> {
        let (tx, _) = broadcast::channel(256);
        let shared = Shared {
            tx,
            history: Arc::new(Mutex::new(VecDeque::new())),
            clients: Arc::new(Mutex::new(0)),
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_io()
            .enable_time()
            .build()
            .map_err(|e| MonitorError::Http(format!("cannot start the page's runtime: {e}")))?;
        let listener = rt
            .block_on(tokio::net::TcpListener::bind(addr))
            .map_err(|e| {
                MonitorError::Http(format!(
                    "cannot listen on {addr}: {e} (is the port taken? give another --http port)"
                ))
            })?;
        let addr = listener
            .local_addr()
            .map_err(|e| MonitorError::Http(e.to_string()))?;
        let app = Router::new()
            .route("/", get(|| async { Html(PAGE) }))
            .route(
                "/uPlot.iife.min.js",
                get(|| async { ([(header::CONTENT_TYPE, "text/javascript")], UPLOT_JS) }),
            )
            .route(
                "/uPlot.min.css",
                get(|| async { ([(header::CONTENT_TYPE, "text/css")], UPLOT_CSS) }),
            )
            .route("/events", get(events))
            .with_state(shared.clone());
        let thread = std::thread::Builder::new()
            .name("monitor-http".into())
            .spawn(move || {
                rt.block_on(async move {
                    if let Err(e) = axum::serve(listener, app).await {
                        eprintln!("[monitor] the page's server stopped: {e}");
                    }
                });
            })
            .map_err(|e| MonitorError::Http(format!("cannot start the page's thread: {e}")))?;
        Ok(PageServer {
            shared,
            addr,
            _thread: thread,
        })
    }

    /// Sends one update to every open page and keeps it for late ones.
    pub fn publish(&self, json: String) {
        let msg: Arc<str> = json.into();
        {
            let mut h = lock(&self.shared.history);
            h.push_back(Arc::clone(&msg));
            if h.len() > HISTORY {
                h.pop_front();
            }
        }
        // No page open: nothing to do (the history has it).
        let _ = self.shared.tx.send(msg);
    }

    /// Pages that connected so far.
    pub fn clients(&self) -> u64 {
        *lock(&self.shared.clients)
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// `/events`: the history, then every new update. A page too slow to
/// keep up skips updates (the broadcast channel lags it), never the loop.
async fn events(State(s): State<Shared>) -> impl IntoResponse {
    *lock(&s.clients) += 1;
    // Subscribe before copying the history: nothing falls in between
    // (an update in both is drawn twice, harmlessly: the page orders by time).
    let rx = s.tx.subscribe();
    let past: Vec<Arc<str>> = lock(&s.history).iter().cloned().collect();
    let past = tokio_stream::iter(past.into_iter().map(Ok));
    let live = BroadcastStream::new(rx).filter_map(|m| m.ok().map(Ok));
    let stream = past
        .chain(live)
        .map(|m: Result<Arc<str>, std::convert::Infallible>| {
            m.map(|text| Event::default().data(&*text))
        });
    Sse::new(stream).keep_alive(KeepAlive::default())
}
