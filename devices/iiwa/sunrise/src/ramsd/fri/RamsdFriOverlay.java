package ramsd.fri;

import static com.kuka.roboticsAPI.motionModel.BasicMotions.positionHold;

import java.util.concurrent.TimeUnit;
import java.util.concurrent.TimeoutException;

import javax.inject.Inject;

import com.kuka.connectivity.fastRobotInterface.ClientCommandMode;
import com.kuka.connectivity.fastRobotInterface.FRIChannelInformation;
import com.kuka.connectivity.fastRobotInterface.FRIChannelInformation.FRIConnectionQuality;
import com.kuka.connectivity.fastRobotInterface.FRIChannelInformation.FRISessionState;
import com.kuka.connectivity.fastRobotInterface.FRIConfiguration;
import com.kuka.connectivity.fastRobotInterface.FRIJointOverlay;
import com.kuka.connectivity.fastRobotInterface.FRISession;
import com.kuka.connectivity.fastRobotInterface.IFRISessionListener;
import com.kuka.roboticsAPI.applicationModel.RoboticsAPIApplication;
import com.kuka.roboticsAPI.deviceModel.LBR;
import com.kuka.roboticsAPI.executionModel.CommandInvalidException;
import com.kuka.roboticsAPI.motionModel.PositionHold;
import com.kuka.roboticsAPI.motionModel.controlModeModel.PositionControlMode;

/**
 * ramsd robot-side application for the KUKA LBR iiwa 7 R800 (Sunrise.OS 1.x, FRI 1.x).
 *
 * <p>What it does, in order:
 * <ol>
 * <li>reads its settings from the project's process data (ids {@code ramsd_*}, see
 * {@code RoboticsAPI.data.xml.snippet}); a missing entry falls back to the defaults below,
 * an out-of-range value ends the application with an error before anything is sent;</li>
 * <li>opens an FRI session to the ramsd PC (client IP, client port, controller port, send
 * period, receive multiplier) and logs every session-state and quality change;</li>
 * <li>waits until the connection quality is sufficient for commanding (MONITORING_READY), at most
 * {@code ramsd_ready_timeout_s} seconds;</li>
 * <li>holds the current position (no approach motion of its own) in position control with a
 * joint-position FRI overlay ({@link ClientCommandMode#POSITION}): from then on the ramsd PC
 * commands the joint positions, within the robot's own safety configuration;</li>
 * <li>when the overlay ends (client stopped sending, quality fell below GOOD, the operator stopped
 * the application, a safety stop) it logs why, closes the session and ends, leaving the robot
 * standing where it is. With {@code ramsd_reconnect = true} it goes back to step 2 instead.</li>
 * </ol>
 *
 * <p>This file cannot be compiled outside Sunrise Workbench: the com.kuka.* libraries are KUKA's
 * and ship only with Sunrise Workbench and the FRI option package. See README.md.
 */
public class RamsdFriOverlay extends RoboticsAPIApplication
{
    // Defaults, used when the process data entry is absent. KUKA's KLI default network:
    // controller 172.31.1.147, PC 172.31.1.148.
    static final String DEFAULT_CLIENT_IP = "172.31.1.148";
    static final int DEFAULT_CLIENT_PORT = 30200;
    static final int DEFAULT_CONTROLLER_PORT = 30200;
    static final int DEFAULT_SEND_PERIOD_MS = 5;
    static final int DEFAULT_RECEIVE_MULTIPLIER = 1;
    static final int DEFAULT_READY_TIMEOUT_S = 60;
    static final boolean DEFAULT_RECONNECT = false;

    // Accepted ranges. FRI ports 30200-30209 (as checked by the KUKA SDK clients);
    // send period 1-10 ms for joint-position control.
    static final int MIN_PORT = 30200;
    static final int MAX_PORT = 30209;
    static final int MIN_SEND_PERIOD_MS = 1;
    static final int MAX_SEND_PERIOD_MS = 10;
    static final int MIN_RECEIVE_MULTIPLIER = 1;
    static final int MAX_RECEIVE_MULTIPLIER = 10;
    static final int MIN_READY_TIMEOUT_S = 1;
    static final int MAX_READY_TIMEOUT_S = 3600;

    /** Pause between two sessions when reconnecting. */
    static final long RECONNECT_PAUSE_MS = 2000;

    @Inject
    private LBR _lbr;

    private String _clientIp;
    private int _clientPort;
    private int _controllerPort;
    private int _sendPeriodMs;
    private int _receiveMultiplier;
    private int _readyTimeoutS;
    private boolean _reconnect;

    /** The open session, or null; also closed by dispose() if the application is stopped. */
    private volatile FRISession _session;

    /** Outcome of one session, for the log and for the reconnect decision. */
    private enum Outcome
    {
        NOT_READY, // quality never became sufficient
        OVERLAY_ENDED, // the overlay motion ended (client gone, quality drop, stop)
        CONFIG_ERROR
    }

    @Override
    public void initialize()
    {
        _clientIp = readString("ramsd_client_ip", DEFAULT_CLIENT_IP);
        _clientPort = readInt("ramsd_client_port", DEFAULT_CLIENT_PORT);
        _controllerPort = readInt("ramsd_controller_port", DEFAULT_CONTROLLER_PORT);
        _sendPeriodMs = readInt("ramsd_send_period_ms", DEFAULT_SEND_PERIOD_MS);
        _receiveMultiplier = readInt("ramsd_receive_multiplier", DEFAULT_RECEIVE_MULTIPLIER);
        _readyTimeoutS = readInt("ramsd_ready_timeout_s", DEFAULT_READY_TIMEOUT_S);
        _reconnect = readBoolean("ramsd_reconnect", DEFAULT_RECONNECT);
    }

    @Override
    public void run()
    {
        String problem = validateSettings();
        if (problem != null)
        {
            getLogger().error("ramsd: invalid settings, nothing sent: " + problem);
            return;
        }
        getLogger().info("ramsd: client " + _clientIp + ":" + _clientPort
                + ", controller port " + _controllerPort
                + ", send period " + _sendPeriodMs + " ms"
                + ", receive multiplier " + _receiveMultiplier
                + " (command period " + (_sendPeriodMs * _receiveMultiplier) + " ms)"
                + ", ready timeout " + _readyTimeoutS + " s"
                + ", reconnect " + _reconnect);

        while (true)
        {
            Outcome outcome = runOneSession();
            if (outcome == Outcome.CONFIG_ERROR || !_reconnect)
            {
                break;
            }
            getLogger().info("ramsd: reconnect enabled, opening a new session in "
                    + RECONNECT_PAUSE_MS + " ms (stop the application to end)");
            if (!pause(RECONNECT_PAUSE_MS))
            {
                break;
            }
        }
        getLogger().info("ramsd: application ends; the robot holds its current position");
    }

    /** One FRI session: open, wait for quality, overlay on a position hold, close. */
    private Outcome runOneSession()
    {
        FRIConfiguration config;
        try
        {
            config = FRIConfiguration.createRemoteConfiguration(_lbr, _clientIp);
            config.setPortOnRemote(_clientPort);
            config.setPortOnController(_controllerPort);
            config.setSendPeriodMilliSec(_sendPeriodMs);
            config.setReceiveMultiplier(_receiveMultiplier);
        }
        catch (final RuntimeException e)
        {
            getLogger().error("ramsd: the controller rejected the FRI configuration: "
                    + e.getLocalizedMessage());
            return Outcome.CONFIG_ERROR;
        }

        getLogger().info("ramsd: opening FRI session to " + config.getHostName() + ":"
                + config.getPortOnRemote() + " (send period " + config.getSendPeriodMilliSec()
                + " ms, receive multiplier " + config.getReceiveMultiplier() + ")");

        FRISession session = new FRISession(config);
        _session = session;
        try
        {
            session.addFRISessionListener(new SessionLogger());

            // MONITORING_WAIT -> MONITORING_READY: the client answers in time.
            try
            {
                session.await(_readyTimeoutS, TimeUnit.SECONDS);
            }
            catch (final TimeoutException e)
            {
                FRIChannelInformation info = session.getFRIChannelInformation();
                getLogger().error("ramsd: no sufficient FRI quality within " + _readyTimeoutS
                        + " s (state " + info.getFRISessionState() + ", quality "
                        + info.getQuality() + ", latency " + info.getLatency() + " ms, jitter "
                        + info.getJitter() + " ms). Check that ramsd runs and uses port "
                        + _clientPort + ", that the PC has address " + _clientIp
                        + ", that its firewall passes UDP " + _clientPort
                        + ", and the cable to the KONI/KLI port.");
                return Outcome.NOT_READY;
            }
            getLogger().info("ramsd: FRI quality sufficient ("
                    + session.getFRIChannelInformation().getQuality()
                    + "); starting the joint-position overlay on a position hold");

            // Hold the current position; the overlay adds the client's joint positions.
            FRIJointOverlay overlay = new FRIJointOverlay(session, ClientCommandMode.POSITION);
            PositionHold hold = positionHold(new PositionControlMode(), -1, TimeUnit.SECONDS);
            try
            {
                _lbr.move(hold.addMotionOverlay(overlay));
                getLogger().info("ramsd: overlay motion ended");
            }
            catch (final CommandInvalidException e)
            {
                // The controller aborts the overlay when the client stops answering in time or
                // the quality falls below GOOD.
                logOverlayEnd(session, e);
            }
            catch (final RuntimeException e)
            {
                // Any other abort (safety stop, application stopped): end cleanly all the same.
                logOverlayEnd(session, e);
            }
            getLogger().info("ramsd: robot stopped at " + _lbr.getCurrentJointPosition());
            return Outcome.OVERLAY_ENDED;
        }
        finally
        {
            closeSession(session);
        }
    }

    private void logOverlayEnd(FRISession session, Exception e)
    {
        FRIChannelInformation info = session.getFRIChannelInformation();
        getLogger().warn("ramsd: overlay ended: " + e.getLocalizedMessage() + " (state "
                + info.getFRISessionState() + ", quality " + info.getQuality() + ", latency "
                + info.getLatency() + " ms, jitter " + info.getJitter() + " ms)");
    }

    private void closeSession(FRISession session)
    {
        if (_session == session)
        {
            _session = null;
        }
        try
        {
            session.close();
            getLogger().info("ramsd: FRI session closed");
        }
        catch (final IllegalStateException e)
        {
            // Already closed (for example by dispose()).
            getLogger().info("ramsd: FRI session was already closed");
        }
    }

    @Override
    public void dispose()
    {
        FRISession session = _session;
        if (session != null)
        {
            closeSession(session);
        }
        super.dispose();
    }

    /** Logs state and quality transitions with a hint a lab user understands. */
    private class SessionLogger implements IFRISessionListener
    {
        @Override
        public void onFRISessionStateChanged(FRIChannelInformation info)
        {
            FRISessionState state = info.getFRISessionState();
            getLogger().info("ramsd: FRI session state " + state + " - " + explain(state));
        }

        @Override
        public void onFRIConnectionQualityChanged(FRIChannelInformation info)
        {
            FRIConnectionQuality quality = info.getQuality();
            String text = "ramsd: FRI quality " + quality + " (latency " + info.getLatency()
                    + " ms, jitter " + info.getJitter() + " ms)";
            if (quality == FRIConnectionQuality.GOOD || quality == FRIConnectionQuality.EXCELLENT)
            {
                getLogger().info(text);
            }
            else
            {
                getLogger().warn(text + " - too low for commanding: network or PC load");
            }
        }
    }

    static String explain(FRISessionState state)
    {
        switch (state)
        {
        case IDLE:
            return "no session";
        case MONITORING_WAIT:
            return "waiting for the ramsd PC to answer in time";
        case MONITORING_READY:
            return "quality sufficient, no overlay motion yet";
        case COMMANDING_WAIT:
            return "overlay motion starting";
        case COMMANDING_ACTIVE:
            return "the ramsd PC commands the joint positions";
        default:
            return "";
        }
    }

    // --- settings ------------------------------------------------------------------------------

    /** Returns null if all settings are in range, otherwise what is wrong. */
    String validateSettings()
    {
        if (_clientIp == null || _clientIp.trim().isEmpty())
        {
            return "ramsd_client_ip is empty";
        }
        if (!inRange(_clientPort, MIN_PORT, MAX_PORT))
        {
            return "ramsd_client_port " + _clientPort + " not in " + MIN_PORT + ".." + MAX_PORT;
        }
        if (!inRange(_controllerPort, MIN_PORT, MAX_PORT))
        {
            return "ramsd_controller_port " + _controllerPort + " not in " + MIN_PORT + ".."
                    + MAX_PORT;
        }
        if (!inRange(_sendPeriodMs, MIN_SEND_PERIOD_MS, MAX_SEND_PERIOD_MS))
        {
            return "ramsd_send_period_ms " + _sendPeriodMs + " not in " + MIN_SEND_PERIOD_MS
                    + ".." + MAX_SEND_PERIOD_MS;
        }
        if (!inRange(_receiveMultiplier, MIN_RECEIVE_MULTIPLIER, MAX_RECEIVE_MULTIPLIER))
        {
            return "ramsd_receive_multiplier " + _receiveMultiplier + " not in "
                    + MIN_RECEIVE_MULTIPLIER + ".." + MAX_RECEIVE_MULTIPLIER;
        }
        if (!inRange(_readyTimeoutS, MIN_READY_TIMEOUT_S, MAX_READY_TIMEOUT_S))
        {
            return "ramsd_ready_timeout_s " + _readyTimeoutS + " not in " + MIN_READY_TIMEOUT_S
                    + ".." + MAX_READY_TIMEOUT_S;
        }
        return null;
    }

    private static boolean inRange(int value, int min, int max)
    {
        return value >= min && value <= max;
    }

    /** The process data value as text, or null if the entry does not exist. */
    private String readRaw(String id)
    {
        try
        {
            Object value = getApplicationData().getProcessData(id).getValue();
            return value == null ? null : value.toString().trim();
        }
        catch (final RuntimeException e)
        {
            return null;
        }
    }

    private String readString(String id, String fallback)
    {
        String raw = readRaw(id);
        if (raw == null || raw.isEmpty())
        {
            getLogger().info("ramsd: process data " + id + " not set, using " + fallback);
            return fallback;
        }
        return raw;
    }

    private int readInt(String id, int fallback)
    {
        String raw = readRaw(id);
        if (raw == null || raw.isEmpty())
        {
            getLogger().info("ramsd: process data " + id + " not set, using " + fallback);
            return fallback;
        }
        try
        {
            return Integer.parseInt(raw);
        }
        catch (final NumberFormatException e)
        {
            // An unparsable number is a configuration error: make validateSettings() refuse it.
            getLogger().error("ramsd: process data " + id + " = '" + raw + "' is not an integer");
            return Integer.MIN_VALUE;
        }
    }

    private boolean readBoolean(String id, boolean fallback)
    {
        String raw = readRaw(id);
        if (raw == null || raw.isEmpty())
        {
            return fallback;
        }
        return Boolean.parseBoolean(raw);
    }

    /** Sleeps; false if the application was asked to stop meanwhile. */
    private static boolean pause(long millis)
    {
        try
        {
            Thread.sleep(millis);
            return true;
        }
        catch (final InterruptedException e)
        {
            Thread.currentThread().interrupt();
            return false;
        }
    }

    /** Lets Sunrise Workbench start the application from the PC ("Run as Java application"). */
    public static void main(final String[] args)
    {
        RamsdFriOverlay app = new RamsdFriOverlay();
        app.runApplication();
    }
}
