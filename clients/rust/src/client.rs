//! The connection: TLS and the API key set once, every unary call retried on UNAVAILABLE
//! within its deadline, streams of camera frames answered in order.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use futures::{Stream, StreamExt};
use tonic::metadata::{AsciiMetadataValue, MetadataValue};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use crate::answer::{Answer, ModelVersion, ServerInfo};
use crate::options::{Options, StreamOptions};
use crate::pb::affordance_client::AffordanceClient;
use crate::{Code, Error, Image, pb};

/// The API this client speaks; [`ClientBuilder::connect`] refuses a server without it.
pub const API_VERSION: &str = "sea.v1";

/// A sea-serve connection. Cheap to clone: clones share one HTTP/2 connection.
#[derive(Clone, Debug)]
pub struct Client {
    rpc: AffordanceClient<Channel>,
    authorization: Option<AsciiMetadataValue>,
    timeout: Duration,
    retries: u32,
    server: ServerInfo,
}

/// How to reach the server. `Client::builder("https://robot-gw:50051").api_key(k).connect()`.
#[derive(Debug, Clone)]
pub struct ClientBuilder {
    url: String,
    api_key: Option<String>,
    ca_pem: Option<Vec<u8>>,
    identity: Option<(Vec<u8>, Vec<u8>)>,
    domain: Option<String>,
    timeout: Duration,
    connect_timeout: Duration,
    retries: u32,
    max_message_bytes: usize,
}

impl ClientBuilder {
    /// The API key the server was started with (`--api-key`), sent as a bearer token.
    pub fn api_key(mut self, key: impl Into<String>) -> Self {
        self.api_key = Some(key.into());
        self
    }

    /// Trust this CA (PEM) for an `https://` server instead of the public web roots.
    pub fn ca_pem(mut self, pem: impl Into<Vec<u8>>) -> Self {
        self.ca_pem = Some(pem.into());
        self
    }

    /// Present this client certificate (PEM chain and key) to a server that asks for one.
    pub fn identity(mut self, cert_pem: impl Into<Vec<u8>>, key_pem: impl Into<Vec<u8>>) -> Self {
        self.identity = Some((cert_pem.into(), key_pem.into()));
        self
    }

    /// The name the server's certificate must carry, when it differs from the URL's host.
    pub fn domain(mut self, name: impl Into<String>) -> Self {
        self.domain = Some(name.into());
        self
    }

    /// The default deadline of a unary call, retries included (10 s).
    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// How long connecting may take (10 s).
    pub fn connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = timeout;
        self
    }

    /// Retries of a unary call the server answered UNAVAILABLE (overloaded, over its memory
    /// budget, not ready): 3. Each waits the server's `retry-after`, else a backoff.
    pub fn retries(mut self, retries: u32) -> Self {
        self.retries = retries;
        self
    }

    /// The largest message sent or received (64 MiB; float heatmaps of big images are large).
    pub fn max_message_bytes(mut self, bytes: usize) -> Self {
        self.max_message_bytes = bytes;
        self
    }

    /// Connects, and checks that the server speaks [`API_VERSION`].
    pub async fn connect(self) -> Result<Client, Error> {
        let mut endpoint = Endpoint::from_shared(self.url.clone())
            .map_err(|e| Error::Connect(format!("{}: {e}", self.url)))?
            .connect_timeout(self.connect_timeout)
            // A stream has no deadline: pings find a server that vanished without a word.
            .http2_keep_alive_interval(Duration::from_secs(30))
            .keep_alive_timeout(Duration::from_secs(10));
        let https = self.url.starts_with("https://");
        if !https && (self.ca_pem.is_some() || self.identity.is_some()) {
            // tonic would connect in plaintext: an `http://` URL never uses TLS.
            return Err(Error::Connect(format!(
                "{}: a CA or client certificate needs an https:// URL",
                self.url
            )));
        }
        if https {
            let mut tls = ClientTlsConfig::new();
            tls = match &self.ca_pem {
                Some(pem) => tls.ca_certificate(Certificate::from_pem(pem)),
                None => tls.with_webpki_roots(),
            };
            if let Some((cert, key)) = &self.identity {
                tls = tls.identity(Identity::from_pem(cert, key));
            }
            if let Some(domain) = &self.domain {
                tls = tls.domain_name(domain);
            }
            endpoint = endpoint
                .tls_config(tls)
                .map_err(|e| Error::Connect(format!("TLS: {e}")))?;
        }
        let channel = endpoint
            .connect()
            .await
            .map_err(|e| Error::Connect(format!("{}: {}", self.url, source_chain(&e))))?;
        let authorization = match &self.api_key {
            Some(key) => Some(
                MetadataValue::try_from(format!("Bearer {key}"))
                    .map_err(|_| Error::Connect("the API key is not printable ASCII".into()))?,
            ),
            None => None,
        };
        let rpc = AffordanceClient::new(channel)
            .max_decoding_message_size(self.max_message_bytes)
            .max_encoding_message_size(self.max_message_bytes);
        let mut client = Client {
            rpc,
            authorization,
            timeout: self.timeout,
            retries: self.retries,
            server: ServerInfo {
                name: String::new(),
                version: String::new(),
                api_versions: Vec::new(),
            },
        };
        client.server = client.check_server().await?;
        Ok(client)
    }
}

impl Client {
    /// A builder for the server at `url` (`http://host:port` or `https://host:port`).
    pub fn builder(url: impl Into<String>) -> ClientBuilder {
        ClientBuilder {
            url: url.into(),
            api_key: None,
            ca_pem: None,
            identity: None,
            domain: None,
            timeout: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(10),
            retries: 3,
            max_message_bytes: 64 << 20,
        }
    }

    /// Connects to `url` with the defaults (no TLS material beyond the public roots, no key).
    pub async fn connect(url: impl Into<String>) -> Result<Client, Error> {
        Client::builder(url).connect().await
    }

    /// The server this client checked on connect.
    pub fn server_info(&self) -> &ServerInfo {
        &self.server
    }

    /// The ranked intentions about one image, with their heatmaps.
    ///
    /// ```
    /// use sea_client::{Client, Image, Options};
    /// # include!(concat!(env!("CARGO_MANIFEST_DIR"), "/doctest/server.rs"));
    /// # #[tokio::main(flavor = "current_thread")]
    /// # async fn main() -> Result<(), sea_client::Error> {
    /// # let server = doc_server(&[]);
    /// # let jpeg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/sea-tiny/golden/case0.jpg");
    /// let client = Client::connect(server.url.as_str()).await?; // "http://host:50051"
    /// let photo = Image::open(jpeg).unwrap(); // a JPEG file, sent as it is
    /// let answer = client.predict(photo, Options::new().top_k(3)).await?;
    /// for i in &answer.intentions {
    ///     println!("{} ({:.2})", i.caption, i.score);
    /// }
    /// if let Some(map) = answer.intentions.first().and_then(|i| i.heatmap.as_ref()) {
    ///     let values = map.values()?; // ndarray::Array2<f32>, height × width
    ///     println!("peak {:?}, {} rows", map.peak, values.nrows());
    /// #   assert_eq!(values.dim(), (240, 320));
    /// }
    /// # assert_eq!(answer.intentions.len(), 3);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn predict(
        &self,
        image: impl Into<Image>,
        options: Options,
    ) -> Result<Answer, Error> {
        let mut request = options.request();
        image.into().into_request(&mut request);
        let response = self
            .unary(options.timeout, request, |mut rpc, r| async move {
                rpc.predict(r).await
            })
            .await?;
        Ok(Answer::from(response))
    }

    /// Camera frames in, answers out, in frame order. Each item is one frame's answer (its
    /// failure, e.g. [`Code::Stale`] or [`Code::Superseded`], is that item's error); the
    /// stream itself fails only when the connection does. A stream has no deadline.
    ///
    /// ```
    /// use futures::StreamExt;
    /// use sea_client::{Client, Frame, StreamOptions};
    /// # include!(concat!(env!("CARGO_MANIFEST_DIR"), "/doctest/server.rs"));
    /// # #[tokio::main(flavor = "current_thread")]
    /// # async fn main() -> Result<(), sea_client::Error> {
    /// # let server = doc_server(&[]);
    /// # let frames = vec![image::RgbImage::new(320, 240); 4];
    /// let client = Client::connect(server.url.as_str()).await?; // "http://host:50051"
    /// let camera = futures::stream::iter(frames.into_iter().map(Frame::now));
    /// let options = StreamOptions { latest_only: true, ..Default::default() };
    /// let mut answers = client.stream(camera, options).await?;
    /// # let mut answered = 0;
    /// while let Some(frame) = answers.next().await {
    ///     match frame?.result {
    ///         Ok(answer) => println!("{}", answer.intentions[0].caption),
    ///         Err(e) => println!("skipped: {}", e.code()),
    ///     }
    /// #   answered += 1;
    /// }
    /// # assert_eq!(answered, 4, "one answer per frame");
    /// # Ok(())
    /// # }
    /// ```
    pub async fn stream<S>(
        &self,
        frames: S,
        options: StreamOptions,
    ) -> Result<impl Stream<Item = Result<StreamAnswer, Error>> + use<S>, Error>
    where
        S: Stream<Item = Frame> + Send + 'static,
    {
        let template = options.options.request();
        let max_age_ms = options
            .max_age
            .map(|d| u32::try_from(d.as_millis()).unwrap_or(u32::MAX))
            .unwrap_or(0);
        let latest_only = options.latest_only;
        let requests = frames.enumerate().map(move |(i, frame)| {
            let mut r = template.clone();
            r.frame_id = frame.id.unwrap_or(i as u64);
            r.capture_time_us = frame.capture_time.map(micros_since_epoch).unwrap_or(0);
            r.max_age_ms = max_age_ms;
            r.latest_only = latest_only;
            frame.image.into_request(&mut r);
            r
        });
        let mut rpc = self.rpc.clone();
        let request = self.authorize(tonic::Request::new(requests));
        let answers = rpc.predict_stream(request).await?.into_inner();
        Ok(answers.map(|item| {
            let r = item?;
            Ok(StreamAnswer {
                frame_id: r.frame_id,
                capture_time_us: r.capture_time_us,
                result: match r.error.clone() {
                    Some(e) => Err(frame_error(e)),
                    None => Ok(Answer::from(r)),
                },
            })
        }))
    }

    /// The model's vocabularies, valid pairs and preprocessing (`None`: the default model).
    pub async fn model(&self, name: Option<&str>) -> Result<pb::ModelInfo, Error> {
        let request = pb::GetModelRequest {
            model_name: name.unwrap_or_default().to_string(),
            model_version: String::new(),
        };
        self.unary(
            None,
            request,
            |mut rpc, r| async move { rpc.get_model(r).await },
        )
        .await
    }

    /// Every model version the server knows, with its state; and the default model's name.
    pub async fn models(&self) -> Result<(Vec<ModelVersion>, String), Error> {
        let list = self
            .unary(None, pb::ListModelsRequest {}, |mut rpc, r| async move {
                rpc.list_models(r).await
            })
            .await?;
        let models = list
            .models
            .into_iter()
            .map(|m| ModelVersion {
                name: m.name,
                version: m.version,
                state: m.state,
                reason: m.reason,
            })
            .collect();
        Ok((models, list.default_model))
    }

    async fn check_server(&self) -> Result<ServerInfo, Error> {
        let info = self
            .unary(None, pb::GetServerRequest {}, |mut rpc, r| async move {
                rpc.get_server(r).await
            })
            .await
            .map_err(|e| match e.code() {
                Code::Unimplemented => Error::Incompatible(format!(
                    "the server does not answer sea.v1.Affordance/GetServer: not sea-serve, or one older than this client ({e})"
                )),
                _ => e,
            })?;
        if !info.api_versions.iter().any(|v| v == API_VERSION) {
            return Err(Error::Incompatible(format!(
                "{} {} speaks {:?}; this client speaks {API_VERSION}",
                info.name, info.version, info.api_versions
            )));
        }
        Ok(ServerInfo {
            name: info.name,
            version: info.version,
            api_versions: info.api_versions,
        })
    }

    /// One unary call, retried while the server answers UNAVAILABLE and the deadline allows:
    /// each retry waits the server's `retry-after`, else 100 ms doubling to 2 s.
    async fn unary<Req, Resp, F, Fut>(
        &self,
        timeout: Option<Duration>,
        message: Req,
        call: F,
    ) -> Result<Resp, Error>
    where
        Req: Clone,
        F: Fn(AffordanceClient<Channel>, tonic::Request<Req>) -> Fut,
        Fut: Future<Output = Result<tonic::Response<Resp>, tonic::Status>>,
    {
        let timeout = timeout.unwrap_or(self.timeout);
        let deadline = Instant::now() + timeout;
        let mut backoff = Duration::from_millis(100);
        for attempt in 0.. {
            let left = deadline.saturating_duration_since(Instant::now());
            let mut request = self.authorize(tonic::Request::new(message.clone()));
            request.set_timeout(left);
            let result = match tokio::time::timeout(left, call(self.rpc.clone(), request)).await {
                Ok(result) => result.map_err(Error::from),
                Err(_) => Err(Error::deadline(format!("no answer within {timeout:?}"))),
            };
            let error = match result {
                Ok(response) => return Ok(response.into_inner()),
                Err(e) if e.is_retryable() && attempt < self.retries => e,
                Err(e) => return Err(e),
            };
            let wait = match &error {
                Error::Status {
                    retry_after: Some(wait),
                    ..
                } => *wait,
                _ => backoff,
            };
            backoff = (backoff * 2).min(Duration::from_secs(2));
            if Instant::now() + wait >= deadline {
                return Err(error);
            }
            tokio::time::sleep(wait).await;
        }
        unreachable!("the loop returns")
    }

    fn authorize<T>(&self, mut request: tonic::Request<T>) -> tonic::Request<T> {
        if let Some(value) = &self.authorization {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        request
    }
}

/// One camera frame of a stream.
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: Image,
    /// Echoed in its answer; unset: its position in the stream (0, 1, …).
    pub id: Option<u64>,
    /// When it was captured (the robot's clock, which must agree with the server's for
    /// `max_age`); unset: its age counts from its arrival.
    pub capture_time: Option<SystemTime>,
}

impl Frame {
    pub fn new(image: impl Into<Image>) -> Frame {
        Frame {
            image: image.into(),
            id: None,
            capture_time: None,
        }
    }

    /// A frame captured now.
    pub fn now(image: impl Into<Image>) -> Frame {
        Frame {
            capture_time: Some(SystemTime::now()),
            ..Frame::new(image)
        }
    }

    pub fn id(mut self, id: u64) -> Frame {
        self.id = Some(id);
        self
    }

    pub fn captured_at(mut self, time: SystemTime) -> Frame {
        self.capture_time = Some(time);
        self
    }
}

/// One frame's outcome in a stream.
#[derive(Debug, Clone)]
pub struct StreamAnswer {
    pub frame_id: u64,
    /// The frame's capture time as sent (0: none).
    pub capture_time_us: u64,
    /// Its answer, or why it has none ([`Code::Stale`], [`Code::Superseded`], a bad frame).
    pub result: Result<Answer, Error>,
}

impl StreamAnswer {
    /// Whether the frame was too old to compute.
    pub fn is_stale(&self) -> bool {
        self.error_code() == Some(Code::Stale)
    }

    /// Whether a later `latest_only` frame replaced it.
    pub fn is_superseded(&self) -> bool {
        self.error_code() == Some(Code::Superseded)
    }

    fn error_code(&self) -> Option<Code> {
        self.result.as_ref().err().map(Error::code)
    }
}

/// A stream frame's error, with the gRPC status its code has on a unary call.
fn frame_error(e: pb::Error) -> Error {
    let code = Code::parse(&e.code);
    Error::Status {
        status: code.status(),
        code,
        message: e.message,
        retry_after: None,
    }
}

fn micros_since_epoch(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// An error with its causes ("transport error: tcp connect error: Connection refused").
fn source_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}
