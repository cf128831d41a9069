//! The ROS 2 transport, speaking rmw_zenoh's wire (ROS 2 Jazzy and later) over Zenoh:
//! `wire` holds the names and framing (key expressions, liveliness tokens for the ROS graph,
//! QoS strings, the per-message attachment, RIHS01 type hashes), `msgs` the messages
//! sea-serve reads and writes (`sensor_msgs` images in, `ros/sea_msgs` out) as CDR,
//! `translate` turns them into the engine's values and back, and `settings` the flags. With
//! the `ros2` cargo feature (the default), `node` is sea-serve's node on a Zenoh session,
//! `camera` answers each input topic and `service` the `sea_msgs/srv/Query` service.
//!
//! `wire` and `msgs` are tested against `tests/fixtures/ros2/wire.json`, which rosbags
//! computes from ROS 2's standard types and the `.msg` files of `ros/sea_msgs`
//! (`tests/python/ros2_wire.py`).

pub mod msgs;
pub mod settings;
pub mod translate;
pub mod wire;

#[cfg(feature = "ros2")]
pub mod camera;
#[cfg(feature = "ros2")]
pub mod node;
#[cfg(feature = "ros2")]
pub mod service;

#[cfg(feature = "ros2")]
pub use transport::start;

#[cfg(feature = "ros2")]
mod transport {
    use std::sync::Arc;
    use std::time::Duration;

    use tokio_util::sync::CancellationToken;

    use super::settings::Ros2Settings;
    use super::{camera, node, service};
    use crate::api::state::{AppState, Link};

    /// How often the Zenoh link is looked at for `/readyz`.
    const LINK_POLL: Duration = Duration::from_millis(500);

    /// Joins the ROS graph (the session open, every entity declared) and returns the
    /// transport, which answers until `stop`, finishes what it has read, leaves the graph
    /// and returns.
    pub async fn start(
        settings: Ros2Settings,
        state: Arc<AppState>,
        stop: CancellationToken,
    ) -> anyhow::Result<impl Future<Output = anyhow::Result<()>> + Send + 'static> {
        let settings = Arc::new(settings);
        let node = node::open(&settings).await?;
        report_link(&node, &settings, &state).await;
        let mut parts = Vec::new();
        for input in &settings.inputs {
            let camera =
                camera::Camera::declare(&node, input.clone(), settings.clone(), state.clone())
                    .await?;
            parts.push(tokio::spawn(camera.serve(stop.clone())));
        }
        if !settings.query_service.is_empty() {
            let service = service::Service::declare(&node, settings.clone(), state.clone()).await?;
            parts.push(tokio::spawn(service.serve(stop.clone())));
        }
        // Last: a declaration that fails above leaves no task holding the node.
        parts.push(tokio::spawn(watch_link(
            node.clone(),
            settings.clone(),
            state.clone(),
            stop.clone(),
        )));
        tracing::info!(node = %node.name(), zid = %node.session.zid(), connect = ?settings.connect, listen = ?settings.listen, "ROS 2 node on Zenoh");
        Ok(async move {
            let mut first = Ok(());
            for part in parts {
                let r = part.await.map_err(anyhow::Error::from).and_then(|r| r);
                if first.is_ok() {
                    first = r;
                }
            }
            node.close().await?;
            first
        })
    }

    /// Records the node's Zenoh link as it is now (readiness follows it when required); a
    /// session that cannot say within [`LINK_POLL`] counts as down.
    async fn report_link(node: &node::Node, settings: &Ros2Settings, state: &AppState) {
        let links = tokio::time::timeout(LINK_POLL, node.links()).await;
        let up = matches!(links, Ok((routers, peers)) if routers + peers > 0);
        let detail = match links {
            Ok((routers, peers)) if up => format!("{routers} Zenoh router(s), {peers} peer(s)"),
            Ok(_) => format!(
                "no Zenoh router or peer connected (connect: [{}], listen: [{}])",
                settings.connect.join(", "),
                settings.listen.join(", ")
            ),
            Err(_) => "the Zenoh session did not say what it is connected to".into(),
        };
        let required = settings.require_link;
        state.set_link(
            camera::TRANSPORT,
            Link {
                up,
                detail,
                required,
            },
        );
    }

    /// Keeps the link's record current until `stop`.
    async fn watch_link(
        node: Arc<node::Node>,
        settings: Arc<Ros2Settings>,
        state: Arc<AppState>,
        stop: CancellationToken,
    ) -> anyhow::Result<()> {
        loop {
            tokio::select! {
                _ = stop.cancelled() => return Ok(()),
                _ = tokio::time::sleep(LINK_POLL) => report_link(&node, &settings, &state).await,
            }
        }
    }
}
